"""The bundled drives in vcan_fixtures/: PREFIX.log + PREFIX.nmea + PREFIX.json (what made them)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from canspoofd.errors import CanspoofdError

# The checkout's vcan_fixtures/ (an editable install, or running from the source tree).
DEFAULT_DIR = Path(__file__).resolve().parents[3] / "vcan_fixtures"
DEMO_FIXTURE = "attack_turn"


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
        name = self.meta.get("profile", "dbc/demo.toml")
        path = Path(name)
        return path if path.is_absolute() else self.can_log.parent.parent / path


def find_fixture(name: str, directory: Path = DEFAULT_DIR) -> Fixture:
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


def list_fixtures(directory: Path = DEFAULT_DIR) -> list[Fixture]:
    if not directory.is_dir():
        return []
    return [
        find_fixture(p.stem, directory)
        for p in sorted(directory.glob("*.json"))
        if (directory / f"{p.stem}.log").exists()
    ]
