"""What the wheel ships: the DBCs and profiles (``dbc/``) and the demo drives (``fixtures/``).

A demo drive is PREFIX.log + PREFIX.nmea + PREFIX.json (what made it). The files are read through
``importlib.resources``; the build copies them from the repository's top-level ``dbc/`` and
``vcan_fixtures/`` (``[tool.hatch.build.targets.wheel.force-include]`` in pyproject.toml).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from canspoofd.errors import CanspoofdError

DEMO_FIXTURE = "attack_turn"
DEMO_PROFILE = "demo.toml"


@dataclass(frozen=True, slots=True)
class _Layout:
    dbc: Path
    fixtures: Path


@cache
def _layout() -> _Layout:
    package = resources.files(__name__)
    if isinstance(package, Path) and (package / "dbc").is_dir():
        return _Layout(package / "dbc", package / "fixtures")
    # An editable install (`pip install -e .`, what `make` builds) imports the package from src/,
    # where the build copies nothing: the files are the repository's own top-level folders, beside
    # the pyproject.toml above this package.
    here = Path(__file__).resolve().parent
    for folder in here.parents:
        if (folder / "pyproject.toml").is_file():
            if (folder / "dbc").is_dir():
                return _Layout(folder / "dbc", folder / "vcan_fixtures")
            break
    raise CanspoofdError(
        f"the bundled DBCs and profiles are missing from {here}: reinstall canspoofd"
    )


def dbc_dir() -> Path:
    """The shipped DBCs and vehicle profiles."""
    return _layout().dbc


def profile_path(name: str = DEMO_PROFILE) -> Path:
    """A shipped profile by file name: ``demo.toml``, ``toyota_rav4_2018``, ``ford_openxc``."""
    path = dbc_dir() / (name if name.endswith(".toml") else f"{name}.toml")
    if not path.is_file():
        known = ", ".join(p.name for p in sorted(dbc_dir().glob("*.toml")))
        raise CanspoofdError(f"no shipped profile '{name}' in {dbc_dir()} (have: {known})")
    return path


def fixtures_dir() -> Path:
    """The shipped demo drives."""
    return _layout().fixtures


@dataclass(frozen=True, slots=True)
class Fixture:
    name: str
    can_log: Path
    nmea: Path
    meta: dict[str, Any]

    @property
    def attack(self) -> str:
        return str(self.meta.get("attack", {}).get("kind", "none"))

    @property
    def attack_start(self) -> float | None:
        start = self.meta.get("attack", {}).get("start_time")
        return float(start) if start is not None else None

    @property
    def profile_path(self) -> Path:
        """The profile that made the drive. A relative path is the simulator's ``--profile`` as
        run from the repository root (``dbc/demo.toml``): it is read against the fixture folder's
        parent, which holds ``dbc/`` both in the repository and in the installed package."""
        path = Path(self.meta.get("profile", f"dbc/{DEMO_PROFILE}"))
        return path if path.is_absolute() else self.can_log.parent.parent / path


def find_fixture(name: str, directory: Path | None = None) -> Fixture:
    """The drive ``name`` in ``directory`` (default: the shipped ones)."""
    directory = fixtures_dir() if directory is None else directory
    meta_path = directory / f"{name}.json"
    if not meta_path.exists():
        known = ", ".join(f.name for f in list_fixtures(directory)) or "none"
        raise CanspoofdError(
            f"no fixture '{name}' in {directory} (have: {known}); "
            "regenerate them with `make fixtures`"
        )
    return Fixture(
        name,
        directory / f"{name}.log",
        directory / f"{name}.nmea",
        json.loads(meta_path.read_text()),
    )


def list_fixtures(directory: Path | None = None) -> list[Fixture]:
    """Every drive in ``directory`` (default: the shipped ones), by name."""
    directory = fixtures_dir() if directory is None else directory
    if not directory.is_dir():
        return []
    return [
        find_fixture(p.stem, directory)
        for p in sorted(directory.glob("*.json"))
        if (directory / f"{p.stem}.log").exists()
    ]
