"""The shipped JSON Schema is the event dataclasses', and every event canspoofd emits meets it."""

from __future__ import annotations

import copy
import functools
import json

import jsonschema
import pytest

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.data import find_fixture
from canspoofd.model.events import GpsOffset
from canspoofd.model.profile import load_profile
from canspoofd.model.schema import event_classes, event_schema, render, schema_path
from canspoofd.offline.replay import replay
from conftest import FIXTURES, REPO


@functools.cache
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(schema_path().read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def errors(event: dict) -> list[str]:
    return [e.message for e in validator().iter_errors(event)]


def test_the_shipped_schema_is_the_one_the_dataclasses_make():
    assert schema_path().read_text() == render(), (
        "src/canspoofd/data/events.schema.json is stale: run `python -m canspoofd.model.schema`"
    )


def test_every_event_kind_has_its_own_definition():
    schema = event_schema()
    kinds = [cls.kind for cls in event_classes()]
    assert len(kinds) == len(set(kinds)) >= 10
    assert [ref["$ref"] for ref in schema["oneOf"]] == [f"#/$defs/{k}" for k in kinds]


def test_every_event_of_the_golden_files_meets_the_schema():
    lines = [
        line
        for path in sorted((REPO / "tests" / "golden").glob("*.jsonl"))
        for line in path.read_text().splitlines()
    ]
    assert len(lines) > 50
    for line in lines:
        assert errors(json.loads(line)) == [], line


@functools.cache
def full_replay(name: str, detector: str) -> tuple[dict, ...]:
    """Every event of a drive, positions and calibration included, the GPS offset given."""
    fixture = find_fixture(name, FIXTURES)
    profile = load_profile(fixture.profile_path)
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        detector_name=detector,
        positions=True,
        learner=OnlineCalibrator(profile),
    )
    offset = GpsOffset(time=0.0, offset_s=0.0, sigma_s=None, method="given", samples=0)
    return tuple(
        json.loads(e.to_json())
        for e in replay(engine, fixture.can_log, fixture.nmea, gps_offset=offset)
    )


@pytest.mark.slow
@pytest.mark.parametrize("detector", ["paper", "consistency"])
@pytest.mark.parametrize("name", ["attack_delay", "dropout_30s"])
def test_every_event_of_a_full_replay_meets_the_schema(name, detector):
    events = full_replay(name, detector)
    kinds = {e["event"] for e in events}
    assert {"started", "gps_offset", "position", "state", "calibration", "summary"} <= kinds
    for event in events:
        assert errors(event) == [], event


@pytest.mark.slow
@pytest.mark.parametrize(
    "mutate",
    [
        lambda e: e.update(state="BOGUS"),
        lambda e: e.update(mavlink=1.5),
        lambda e: e.update(extra=1),
        lambda e: e.pop("reason"),
        lambda e: e.update(time=None),  # what a non-finite time would serialise to
    ],
    ids=["state", "mavlink", "extra_key", "missing_key", "non_finite_time"],
)
def test_a_wrong_state_event_fails_the_schema(mutate):
    state = next(e for e in full_replay("attack_delay", "consistency") if e["event"] == "state")
    assert errors(state) == []
    broken = copy.deepcopy(state)
    mutate(broken)
    assert errors(broken) != []
