"""Commissioning: one drive of the car teaches the profile what the online learner learns live.

The drive is replayed through the engine with the online learner
(``core/online_calibration.py``), every fix trusted: a commissioning drive
is one whose GPS is known good, as ``canspoofd calibrate`` assumes (GPS
losses still freeze the learner, as live). The learned figures are applied
as the daemon applies a state file at its next start (``apply_learned``), and
the profile says it is calibrated for the figures the learner reports valid.
"""

from __future__ import annotations

from dataclasses import replace

from canspoofd.core.engine import Engine, Method
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.learn.state_file import apply_learned
from canspoofd.model.profile import CalibratedFigure, VehicleProfile
from canspoofd.offline.replay import Drive, replay_drive


def commission(
    profile: VehicleProfile, drive: Drive, *, method: Method = "kinematic"
) -> VehicleProfile:
    """``profile`` with what the online learner learned on ``drive``, calibrated for the figures
    it reports valid (the steering ratio and offset after 10 s of turning spans, the speed scale
    after 20 s of straight ones) and for those the profile was already calibrated for."""
    learner = OnlineCalibrator(profile)
    engine = Engine(
        profile=profile,
        method=method,
        detector_name="consistency",
        p_false=0.0,  # the consistency tests with no gate: every fix passes
        learner=learner,
    )
    replay_drive(engine, drive)
    valid: set[CalibratedFigure] = set(profile.calibrated)
    if learner.steering_valid:
        valid |= {"steering_ratio", "steering_offset_deg"}
    if learner.scale_valid:
        valid.add("speed_scale")
    return replace(apply_learned(profile, learner.current()), calibrated=frozenset(valid))
