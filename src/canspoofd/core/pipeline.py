"""The one interface the engine tests GPS through, whichever pipeline is behind it.

Two pipelines implement it:

- the paper's (``canspoofd.core.paper.pipeline``): the integrator's dead reckoning re-anchored on
  trusted fixes, and a distance threshold over consecutive fixes;
- the estimator's (``canspoofd.core.estimator.pipeline``): an EKF with a bank of long-horizon
  runs, and chi-square consistency tests on its innovations.

The engine feeds a pipeline the CAN samples and the fixes in time order and reads back a
``Verdict`` per fix; it never asks which pipeline it holds. What the names mean here, the
methods, detectors and verdicts, is defined once, for the pipelines and the command line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Literal, Protocol, get_args

from canspoofd.core.kinematics import Pose
from canspoofd.model.events import ClearReason, Disagreement, Figure, Manoeuvre
from canspoofd.model.samples import CanSample, GpsFix

# The motion model driven by CAN: the paper's Method I (kinematic) or Method II (regression).
Method = Literal["kinematic", "regression"]
# The rule that tests a fix: the paper's distance threshold or the estimator's consistency tests.
DetectorName = Literal["paper", "consistency"]
METHODS: tuple[Method, ...] = get_args(Method)
DETECTORS: tuple[DetectorName, ...] = get_args(DetectorName)
# What the command line and the daemon run; the Engine's own default is the paper's rule, the
# baseline.
DEFAULT_DETECTOR: DetectorName = "consistency"

# Below this CAN speed the car is stopped: a wheel-speed sensor's floor is about 0.5 m/s
# (1.8 km/h), where its pulses come too far apart to measure.
STOPPED_MPS = 0.5
# Past this yaw rate the car is turning: a bend of about 290 m radius at 10 m/s, well over the
# steering noise of holding a straight lane.
TURNING_RAD_PER_S = math.radians(2.0)


def manoeuvre(speed_mps: float | None, yaw_rate_rad_per_s: float | None) -> Manoeuvre | None:
    """What the car is doing, from its speed and yaw rate (counter-clockwise positive: left)."""
    if speed_mps is None or yaw_rate_rad_per_s is None:
        return None
    if abs(speed_mps) < STOPPED_MPS:
        return "stopped"
    if yaw_rate_rad_per_s > TURNING_RAD_PER_S:
        return "turning left"
    if yaw_rate_rad_per_s < -TURNING_RAD_PER_S:
        return "turning right"
    return "straight"


class Verdict(Enum):
    """What a detector made of one fix."""

    TRUSTED = "trusted"  # passed: may anchor the reconstruction
    SUSPECT = "suspect"  # over the threshold (or a gate), not yet enough in a row: held back
    DETECTED = "detected"  # this fix raised the alarm
    SPOOFED = "spoofed"  # alarm latched
    CLEARED = "cleared"  # this fix ended the alarm

    @property
    def trusted(self) -> bool:
        return self in (Verdict.TRUSTED, Verdict.CLEARED)


class Detector(Protocol):
    """The alarm, as an alert reports it: latched or not, and the test that raised it."""

    @property
    def latched(self) -> bool: ...
    @property
    def test(self) -> str: ...  # the test that raised the alarm ("distance", "position", ...)
    @property
    def statistic(self) -> float: ...  # its value then
    @property
    def gate(self) -> float: ...  # and the gate it was over
    @property
    def threshold_m(self) -> float | None: ...  # a fixed distance threshold, if the rule has one

    # No clearing before this time: the receiver's own alarm stands while it says so.
    hold_until: float


@dataclass(frozen=True, slots=True)
class FixTest:
    """What a pipeline made of one fix, in the local frame.

    ``verdict`` is None while the pipeline has nothing to test against yet (it is starting);
    otherwise ``predicted`` is the pose the fix was tested against. ``vouched`` is False when the
    receiver's own cues (quality, satellites) say the fix is poor: it teaches nothing, but is still
    tested, because the spoofer writes those cues too.
    """

    verdict: Verdict | None
    predicted: Pose | None = None
    vouched: bool = True


class Pipeline(Protocol):
    """A way of testing GPS against the CAN-driven motion: what the engine calls, and only that."""

    # Whether it reads the engine integrator's pose (the paper's re-anchoring does). One that
    # keeps its own dead reckoning (the estimator's runs) leaves the integrator the CAN clock only.
    reads_integrator_pose: bool

    @property
    def detector(self) -> Detector: ...

    def feed_sample(self, sample: CanSample) -> None:
        """One CAN sample, in time order, after the engine's integrator took it."""

    def test(self, fix: GpsFix, gps_x_m: float, gps_y_m: float, interval_s: float) -> FixTest:
        """Test a fix at ``(gps_x_m, gps_y_m)``, ``interval_s`` after the previous one, and learn
        from it as the verdict allows."""
        ...

    def pose_at(self, time: float) -> Pose | None:
        """The reconstruction at ``time``: the backup position, None before there is one."""
        ...

    def disagreement(self, fix: GpsFix) -> Disagreement:
        """What the test that raised the alarm on ``fix``, the fix just tested, compared, in
        physical units, and what the car was doing; it changes nothing."""
        ...

    def clear_reason(self) -> ClearReason:
        """Why the latest clearing trusted GPS again: the tests, the stretch, the offset."""
        ...

    def learned(self) -> dict[str, Figure]:
        """What the pipeline has learned of the car so far, by figure (empty: it learns nothing)."""
        ...

    def alarm(self, time: float, test: str, statistic: float, gate: float) -> None:
        """Latch the alarm on evidence other than the fixes' (the receiver's own flags), as if a
        fix at ``time`` had raised it: from here GPS teaches nothing until the alarm clears."""

    def can_outage(self, silent_s: float) -> None:
        """CAN was silent ``silent_s`` (over the profile's ``can_timeout_s``) while the alarm was
        latched: at the next fix, an alarm whose reconstruction no longer vouches for the car
        ends (``ClearReason.cause`` ``reconstruction_lost``) and the pipeline starts again from
        fixes."""

    def restart(self) -> None:
        """Nobody knows how the car moved meanwhile (CAN broke off): start again from fixes."""
