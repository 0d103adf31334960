"""Commissioning: one drive of the car teaches the profile what the daemon learns live.

The drive is replayed through the engine with the online learner
(``core/online_calibration.py``), every fix trusted: a commissioning drive
is one whose GPS is known good, as ``canspoofd calibrate`` assumes (GPS
losses still freeze the learner, as live). What it learned, the span
learner's figures and the estimator's, is applied as the daemon applies its
state file at the next start (``state_file.start_profile``): the estimator's
converged figures win, and every figure learned well is marked calibrated.
"""

from __future__ import annotations

from pathlib import Path

from canspoofd.core.engine import Engine, Method
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.learn.state_file import StateLoad, start_profile
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.replay import Drive, replay_drive


def commission(
    profile: VehicleProfile, drive: Drive, *, method: Method = "kinematic"
) -> VehicleProfile:
    """``profile`` with what was learned on ``drive``, calibrated for the figures learned well
    (``state_file.learned_well``) and for those the profile was already calibrated for."""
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
    return start_profile(profile, learned)
