"""Real drives, as evaluation cases, from a folder named by ``--real-data`` or $CANSPOOFD_REAL_DATA.

The folder holds ``real/comma2k19_rav4_highway/`` and ``real/openxc_ford_dearborn/``; each drive
that is there becomes cases, one that is not is left out.

- comma2k19 RAV4: real CAN frames and u-blox fixes, decoded with opendbc's DBC.
- OpenXC Ford: decoded measurements, re-encoded onto the demo DBC first
  (`canspoofd encode-openxc`). Its wheelbase and ratio are unknown, so it is
  evaluated with the shipped profile, and calibrated on the same drive
  (in-sample, as the paper fitted r = 12.4 on its own drives). The shipped
  profile's noise figures were estimated on this drive too, so each half is
  also evaluated with the figures estimated on the other half: out of sample.
  Like the paper, its real turns carry the turn-the-other-way attack, one at
  a time.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path

from canspoofd.data import profile_path
from canspoofd.errors import CanspoofdError
from canspoofd.evaluation.scoring import Case
from canspoofd.learn.calibration import calibrate
from canspoofd.learn.noise_estimation import FIGURES, estimate_noise, with_default_figures
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.offline.openxc import encode, read_trace, write_encoded
from canspoofd.offline.replay import Drive, load_drive
from canspoofd.sim.attacks import find_turns, spoof_turn

REAL_DATA_ENV = "CANSPOOFD_REAL_DATA"
RAV4 = Path("real") / "comma2k19_rav4_highway"
FORD = Path("real") / "openxc_ford_dearborn" / "drivingnew.trace"


def real_data_dir(option: Path | None, environ: Mapping[str, str] = os.environ) -> Path | None:
    """The real-data folder: the option, else $CANSPOOFD_REAL_DATA, else none (fixtures only).

    A folder that is named but does not exist is an error, not an evaluation without it.
    """
    if option is not None:
        folder, named_by = option, "--real-data"
    elif environ.get(REAL_DATA_ENV):
        folder, named_by = Path(environ[REAL_DATA_ENV]), f"${REAL_DATA_ENV}"
    else:
        return None
    if not folder.is_dir():
        raise CanspoofdError(f"real-data folder {folder} (from {named_by}) does not exist")
    return folder


def real_cases(
    real_data: Path | None, work_dir: Path, *, log: Callable[[str], None] = lambda _: None
) -> list[Case]:
    """Every real drive under ``real_data`` as cases; none when ``real_data`` is None."""
    cases: list[Case] = []
    if real_data is None:
        return cases
    rav4 = real_data / RAV4
    if (rav4 / "can0.log").exists():
        profile = load_profile(profile_path("toyota_rav4_2018.toml"))
        cases.append(
            Case(
                "comma2k19_rav4_highway",
                profile,
                load_drive(profile, rav4 / "can0.log", rav4 / "gps.nmea"),
                source="real",
                dropouts=True,
            )
        )
    if (real_data / FORD).exists():
        profile = load_profile(profile_path("ford_openxc.toml"))
        can_log, nmea = encoded_ford(real_data, work_dir)
        drive = load_drive(profile, can_log, nmea)
        cases.append(Case("openxc_ford_dearborn", profile, drive, source="real", dropouts=True))
        fitted = calibrate(profile, drive).apply(profile)
        log(
            f"Ford calibrated on itself: ratio {fitted.steering_ratio}, "
            f"offset {fitted.steering_offset_deg} deg, speed scale {fitted.speed_scale}, "
            + ", ".join(f"{k} {getattr(fitted.estimator, k):g}" for k in FIGURES)
        )
        cases.append(
            Case("openxc_ford_dearborn_calibrated_in_sample", fitted, drive, source="real")
        )
        cases += turn_attacks("openxc_ford_dearborn", profile, drive)
        start, end = drive.fixes[0].time, drive.fixes[-1].time + 1.0
        middle = (start + end) / 2.0
        halves = {"first": drive.between(start, middle), "second": drive.between(middle, end)}
        start_from = with_default_figures(profile)  # not the shipped figures: they saw both halves
        for tested, fitted_on in (("first", "second"), ("second", "first")):
            other = estimate_noise(start_from, halves[fitted_on]).apply(start_from)
            log(
                f"Ford noise figures from its {fitted_on} half: "
                + ", ".join(f"{k} {getattr(other.estimator, k):g}" for k in FIGURES)
            )
            name = f"openxc_ford_dearborn_{tested}_half_noise_from_{fitted_on}"
            cases.append(Case(name, other, halves[tested], source="real"))
            cases += turn_attacks(name, other, halves[tested], since=start)
    if not cases:
        log(f"real drives not found under {real_data}: evaluating the fixtures only")
    return cases


def turn_attacks(
    name: str, profile: VehicleProfile, drive: Drive, *, since: float | None = None
) -> list[Case]:
    """The paper's attack at each real turn of the drive, one case each, named by its seconds
    from ``since``."""
    turns = find_turns(drive.fixes)
    group = f"{name}: the paper's attack at each of its {len(turns)} real turns"
    origin = drive.fixes[0].time if since is None else since
    return [
        Case(
            f"{name}_turn_at_{turn.start_time - origin:.0f}s",
            profile,
            replace(drive, fixes=spoof_turn(drive.fixes, turn)),
            "turn",
            turn.start_time,
            source="real + spoofed GPS",
            group=group,
        )
        for turn in turns
    ]


def encoded_ford(real_data: Path, work_dir: Path) -> tuple[Path, Path]:
    """The Ford trace as a candump log and NMEA, encoded once into ``work_dir``."""
    profile = load_profile(profile_path("ford_openxc.toml"))
    return write_encoded(
        encode(read_trace(real_data / FORD), profile), work_dir / "openxc_ford_dearborn"
    )
