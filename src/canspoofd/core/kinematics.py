"""Method I: the paper's kinematic car-like robot, one explicit Euler step.

    x' = v cos(theta) cos(phi)
    y' = v sin(theta) cos(phi)
    theta' = v sin(phi) / l
    phi = (steering wheel angle - offset) / r

v is the speed, l the wheelbase and r the steering ratio (the paper fitted
r = 12.4 on its Ford). A constant phi drives a circle of radius l / tan(phi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Pose:
    """Planar pose in a metric frame: x east, y north, heading CCW from east."""

    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class KinematicModel:
    wheelbase_m: float
    steering_ratio: float
    steering_offset_rad: float = 0.0

    name = "kinematic"

    def road_wheel_angle_rad(self, steering_wheel_rad: float) -> float:
        return (steering_wheel_rad - self.steering_offset_rad) / self.steering_ratio

    def motion(self, steering_wheel_rad: float) -> tuple[float, float]:
        """(cos phi, sin phi / l): metres along and radians turned per metre of v dt."""
        phi = self.road_wheel_angle_rad(steering_wheel_rad)
        return math.cos(phi), math.sin(phi) / self.wheelbase_m

    def step(self, pose: Pose, speed_mps: float, steering_wheel_rad: float, dt_s: float) -> Pose:
        phi = self.road_wheel_angle_rad(steering_wheel_rad)
        along = speed_mps * math.cos(phi) * dt_s
        return Pose(
            pose.x_m + along * math.cos(pose.heading_rad),
            pose.y_m + along * math.sin(pose.heading_rad),
            pose.heading_rad + speed_mps * math.sin(phi) / self.wheelbase_m * dt_s,
        )
