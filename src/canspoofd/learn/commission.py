"""Commissioning: one drive of the car teaches the profile what the daemon learns live.

The drive is replayed through the engine with the online learner
(``core/online_calibration.py``), every fix trusted: a commissioning drive
is one whose GPS is known good, as ``canspoofd calibrate`` assumes (GPS
losses still freeze the learner, as live). What it learned, the span
learner's figures and the estimator's, is applied as the daemon applies its
state file at the next start (``state_file.start_profile``): the estimator's
converged figures win, and every figure learned well is marked calibrated.
The fix stamps' timing noise is measured on the drive as ``calibrate`` does
(``learn/stamp_noise.py``), and so are, on the car as learned, the receiver's
and the model's noise figures (``learn/noise_estimation.py``): the daemon does
not learn those live, and the gates rest on them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal, get_args

from canspoofd.core.engine import Engine, Method
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.learn.calibration import calibrate
from canspoofd.learn.noise_estimation import NoiseEstimate, estimate_noise
from canspoofd.learn.stamp_noise import measure_stamp_noise, with_stamp_noise
from canspoofd.learn.state_file import StateLoad, start_profile
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.replay import Drive, replay_drive

# How one trusted drive commissions a profile: the online learner (this module, what --state-dir
# learns live, and the noise figures: ``canspoofd commission``), or ``canspoofd calibrate``.
Commissioning = Literal["learner", "calibrate"]
COMMISSIONINGS: tuple[Commissioning, ...] = get_args(Commissioning)


def commission_by(
    how: Commissioning,
    profile: VehicleProfile,
    drive: Drive,
    *,
    method: Method = "kinematic",
    noise: bool = True,
) -> VehicleProfile:
    """``profile`` commissioned on ``drive`` the way ``how`` names."""
    if how == "calibrate":
        return calibrate(profile, drive, noise=noise, method=method).apply(profile)
    return commission(profile, drive, method=method, noise=noise)


def commission(
    profile: VehicleProfile,
    drive: Drive,
    *,
    method: Method = "kinematic",
    noise: bool = True,
    progress: Callable[[int], None] = lambda evaluations: None,
) -> VehicleProfile:
    """``profile`` with what was learned on ``drive``, calibrated for the figures learned well
    (``state_file.learned_well``) and for those the profile was already calibrated for; with
    ``noise``, and the noise figures ``calibrate`` estimates, on the car as learned (``progress``
    counts their replays)."""
    return commission_estimate(profile, drive, method=method, noise=noise, progress=progress)[0]


def commission_estimate(
    profile: VehicleProfile,
    drive: Drive,
    *,
    method: Method = "kinematic",
    noise: bool = True,
    progress: Callable[[int], None] = lambda evaluations: None,
) -> tuple[VehicleProfile, NoiseEstimate | None]:
    """``commission``, and the noise estimate it applied (None without ``noise``): what
    ``canspoofd commission`` prints."""
    # The drive's stamps, as the noise estimate measures them: the learner then weighs the fixes
    # as the daemon will (and without the noise estimate the profile still has them).
    profile = with_stamp_noise(profile, measure_stamp_noise([f.time for f in drive.fixes]))
    learner = OnlineCalibrator(profile)
    engine = Engine(
        profile=profile,
        method=method,
        detector_name="consistency",
        p_false=0.0,  # the consistency tests with no gate: every fix passes
        learner=learner,
    )
    replay_drive(engine, drive)
    # What the daemon would save at the end of this drive, and start from at the next: the span
    # learner's figures, and the estimator's where they converged (learn/state_file.py).
    learned = StateLoad(
        learner.current(),
        "loaded",
        Path(),
        steering_valid=learner.steering_valid,
        scale_valid=learner.scale_valid,
        estimator=engine.pipeline.learned(),
    )
    commissioned = start_profile(profile, learned)
    if not noise:
        return commissioned, None
    estimate = estimate_noise(commissioned, drive, method, progress=progress)
    return estimate.apply(commissioned), estimate
