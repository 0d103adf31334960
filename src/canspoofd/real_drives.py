"""The real drives of the shared data folder, as evaluation cases (skipped when absent)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from canspoofd.evaluation import Case
from canspoofd.profile import load_profile
from canspoofd.replay import load_drive

DEFAULT_SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
PROFILES = Path(__file__).resolve().parents[2] / "profiles"


def real_cases(shared: Path, work_dir: Path, *, log: Callable[[str], None] = lambda _: None) -> list[Case]:
    cases: list[Case] = []
    rav4 = shared / "real" / "comma2k19_rav4_highway"
    if (rav4 / "can0.log").exists():
        profile = load_profile(PROFILES / "toyota_rav4_2018.toml")
        cases.append(Case("comma2k19_rav4_highway", profile,
                          load_drive(profile, rav4 / "can0.log", rav4 / "gps.nmea"), source="real"))
    else:
        log(f"real drives not found under {shared}: evaluating the fixtures only")
    return cases
