"""How long the estimator's innovations stay correlated on clean drives: the figure behind
``[estimator] innovation_tau_s`` (docs/design.md: correlated innovations).

Every fix of a drive is trusted (p_false = 0, as the noise estimation does), the position NIS is
taken once a second, and its autocorrelation at lags of 1-10 s is printed. For Gaussian residuals
correlated as rho, the NIS correlate as rho^2, so a lag-k value q gives tau = 2 k / -ln(q).
Real drives use their own profile as shipped (a spec sheet's: uncalibrated), and the logs' clock
offset that ``replay --gps-offset auto`` estimates.

    .venv/bin/python bench/innovation_correlation.py --real-data ../shared/data
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from canspoofd.core.engine import Engine
from canspoofd.core.estimator.ekf import Assessment
from canspoofd.core.pipeline import Verdict
from canspoofd.data import find_fixture, profile_path
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.offline.gps_offset import estimate_gps_offset
from canspoofd.offline.replay import Drive, load_drive, replay_drive

LAGS_S = range(1, 11)


def drives(real_data: Path | None) -> Iterator[tuple[str, VehicleProfile, Drive]]:
    for name in ("clean_urban", "clean_highway"):
        fixture = find_fixture(name)
        # The simulator's car with a spec sheet's priors: what a new user's first drive meets.
        profile = replace(load_profile(fixture.profile_path), calibrated=frozenset())
        yield name, profile, load_drive(profile, fixture.can_log, fixture.nmea)
    if real_data is None:
        return
    rav4 = real_data / "real" / "comma2k19_rav4_highway"
    if rav4.exists():
        profile = load_profile(profile_path("toyota_rav4_2018.toml"))
        yield "rav4", profile, load_drive(profile, rav4 / "can0.log", rav4 / "gps.nmea")
    idf = real_data / "real" / "idf_nl_commute"
    for folder in sorted(idf.glob("2021*")):
        profile = load_profile(idf / "idf.toml")
        drive = load_drive(profile, folder / "can0.log.gz", folder / "gps.nmea")
        offset = estimate_gps_offset(
            drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
        )
        yield f"idf {folder.name}", profile, drive.with_gps_offset(offset.offset_s)


def nis_series(profile: VehicleProfile, drive: Drive) -> tuple[np.ndarray, np.ndarray]:
    times: list[float] = []
    values: list[float] = []

    def hook(assessment: Assessment, verdict: Verdict) -> None:
        position = assessment.innovations.get("position")
        if position is not None and (not times or assessment.time - times[-1] >= 0.95):
            times.append(assessment.time)
            values.append(position.nis)

    engine = Engine(profile=profile, detector_name="consistency", p_false=0.0, on_assessment=hook)
    replay_drive(engine, drive)
    return np.array(times), np.array(values)


def autocorrelation(times: np.ndarray, values: np.ndarray, lag_s: float) -> float:
    """Pearson correlation of NIS pairs lag_s apart (to 0.3 s), across logger gaps too."""
    j = np.searchsorted(times, times + lag_s - 0.3)
    ok = (j < len(times)) & (times[np.minimum(j, len(times) - 1)] <= times + lag_s + 0.3)
    if ok.sum() < 10:
        return math.nan
    return float(np.corrcoef(values[ok], values[j[ok]])[0, 1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real-data", type=Path, default=None)
    args = parser.parse_args()
    print("drive | fixes | mean NIS (2 if consistent) | NIS autocorrelation at 1..10 s | tau_s")
    for name, profile, drive in drives(args.real_data):
        times, values = nis_series(profile, drive)
        acf = [autocorrelation(times, values, lag) for lag in LAGS_S]
        # tau from lags 2-6 s (lag 1 holds the receiver's own filter, its gps_noise_tau_s).
        taus = [
            2 * k / -math.log(q)
            for k, q in zip(LAGS_S, acf, strict=True)
            if 2 <= k <= 6 and 0 < q < 1
        ]
        tau = float(np.median(taus)) if taus else math.nan
        print(
            f"{name} | {len(values)} | {values.mean():.2f} | "
            + " ".join(f"{q:.2f}" for q in acf)
            + f" | {tau:.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
