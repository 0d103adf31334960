"""The JSON Schema (draft 2020-12) of every event, built from the event dataclasses themselves.

The package ships it as ``canspoofd/data/events.schema.json`` (``schema_path()``), so that a
consumer can validate the stream without importing canspoofd. The dataclasses are the one
source: ``tests/test_schema.py`` fails when the shipped file is not what this module builds, and
``python -m canspoofd.model.schema`` rewrites it.

Every field is required (an event serialises all of its fields) and no other key is allowed.
A float is a JSON number; events are strict JSON, so a non-finite float would be ``null`` and
fail the schema: no input should ever produce one.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import sys
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any

from canspoofd.model import events

SCHEMA_ID = "https://github.com/canspoofd/canspoofd/events.schema.json"
SCHEMA_FILE = "events.schema.json"


def event_classes() -> list[type[events.Event]]:
    """Every event kind, in definition order: all of them live in ``model.events``."""
    return [
        value
        for value in vars(events).values()
        if isinstance(value, type) and issubclass(value, events.Event) and value is not events.Event
    ]


def event_schema() -> dict[str, Any]:
    defs: dict[str, Any] = {}
    kinds: list[dict[str, str]] = []
    for cls in event_classes():
        body = _object(cls, defs)
        body["properties"] = {"event": {"const": cls.kind}, **body["properties"]}
        body["required"] = ["event", *body["required"]]
        defs[cls.kind] = body
        kinds.append({"$ref": f"#/$defs/{cls.kind}"})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": SCHEMA_ID,
        "title": "canspoofd event",
        "description": _doc(events),
        "oneOf": kinds,
        "$defs": dict(sorted(defs.items())),
    }


def schema_path() -> Path:
    """The shipped schema file (in the package's data, or the checkout's ``src/`` tree)."""
    package = resources.files("canspoofd.data")
    if not isinstance(package, Path):
        raise RuntimeError("canspoofd.data is not a folder on disk")
    return package / SCHEMA_FILE


def render() -> str:
    return json.dumps(event_schema(), indent=2) + "\n"


def _object(cls: type, defs: dict[str, Any]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    body: dict[str, Any] = {"type": "object"}
    description = _doc(cls)
    if description:
        body["description"] = description
    body["properties"] = {name: _type(hints[name], defs) for name in names}
    body["required"] = names
    body["additionalProperties"] = False
    return body


def _type(hint: Any, defs: dict[str, Any]) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is float:
        return {"type": "number"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is str:
        return {"type": "string"}
    if hint is type(None):
        return {"type": "null"}
    if origin is typing.Literal:
        return {"enum": list(args)}
    if origin in (types.UnionType, typing.Union):
        return {"anyOf": [_type(arg, defs) for arg in args]}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type(args[1], defs)}
    if origin in (tuple, list):
        return {"type": "array", "items": _type(args[0], defs)}
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        name = hint.__name__
        if name not in defs:
            defs[name] = {}  # reserved first: a type may refer to itself
            defs[name] = _object(hint, defs)
        return {"$ref": f"#/$defs/{name}"}
    raise TypeError(f"no JSON Schema for the event field type {hint!r}: add it to model/schema.py")


def _doc(thing: object) -> str:
    doc = inspect.getdoc(thing) or ""
    if dataclasses.is_dataclass(thing) and doc.startswith(f"{getattr(thing, '__name__', '')}("):
        return ""  # the dataclass's generated signature, not a description
    return doc.split("\n\n", 1)[0].replace("\n", " ")


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else schema_path()
    target.write_text(render())
    print(f"wrote {target}")
