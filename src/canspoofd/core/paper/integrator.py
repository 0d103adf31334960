"""The streaming Euler integrator: the pose advances on every CAN sample.

Speed and steering arrive in separate messages at their own rates. Between
samples both are held (zero-order hold), so the step from the previous sample
time to this one uses the values known at its start: explicit Euler, driven
only by the samples' own timestamps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

from canspoofd.core.kinematics import Pose
from canspoofd.model.samples import CanSample, SpeedSample


class Model(Protocol):
    name: str

    def step(
        self, pose: Pose, speed_mps: float, steering_wheel_rad: float, dt_s: float
    ) -> Pose: ...

    def motion(self, steering_wheel_rad: float) -> tuple[float, float]:
        """(along factor, radians turned per metre of v dt)."""
        ...


class StepOutcome(Enum):
    OK = "ok"
    WAITING = "waiting"  # both signals not seen yet: time advances, the pose does not
    GAP = "gap"  # integrated across a gap longer than max_gap_s (held values)
    BACKWARDS = "time_backwards"  # dropped: older than the last sample


@dataclass(slots=True)
class StreamingIntegrator:
    model: Model
    speed_scale: float = 1.0
    max_gap_s: float = 0.5
    pose: Pose = field(default_factory=Pose)
    time: float | None = None
    speed_mps: float | None = None
    steering_wheel_rad: float | None = None
    odometer_m: float = 0.0
    # False: the CAN clock and held values only (the estimator's pipeline keeps its own runs), no
    # pose to read.
    track_pose: bool = True

    def feed(self, sample: CanSample) -> StepOutcome:
        if self.time is not None and sample.time < self.time:
            return StepOutcome.BACKWARDS
        outcome = StepOutcome.WAITING
        if (
            self.time is not None
            and self.speed_mps is not None
            and self.steering_wheel_rad is not None
        ):
            dt = sample.time - self.time
            if self.track_pose:
                self.pose = self.model.step(self.pose, self.speed_mps, self.steering_wheel_rad, dt)
                self.odometer_m += self.speed_mps * dt
            outcome = StepOutcome.GAP if dt > self.max_gap_s else StepOutcome.OK
        self.time = sample.time
        if isinstance(sample, SpeedSample):
            self.speed_mps = sample.speed_mps * self.speed_scale
        else:
            self.steering_wheel_rad = sample.steering_wheel_rad
        return outcome

    def reset(self) -> None:
        """Start again at the origin, with no sample seen (the bus's clock was the wrong one)."""
        self.pose, self.time, self.odometer_m = Pose(), None, 0.0
        self.speed_mps = self.steering_wheel_rad = None

    @property
    def ready(self) -> bool:
        return self.speed_mps is not None and self.steering_wheel_rad is not None

    @property
    def yaw_rate_rad_per_s(self) -> float | None:
        """The held speed times the held steering's curvature; None before both are seen."""
        if self.speed_mps is None or self.steering_wheel_rad is None:
            return None
        return self.speed_mps * self.model.motion(self.steering_wheel_rad)[1]

    def pose_at(self, time: float) -> Pose:
        """The pose carried (or, for a slightly older time, walked back) to ``time``."""
        if not self.track_pose:
            raise RuntimeError("this integrator keeps the CAN clock only: it has no pose")
        speed, steering = self.speed_mps, self.steering_wheel_rad
        if self.time is None or speed is None or steering is None:
            return self.pose
        dt = max(min(time - self.time, self.max_gap_s), -self.max_gap_s)
        return self.model.step(self.pose, speed, steering, dt)
