"""Method II: the paper's regression from steering-wheel angle to heading.

An absolute heading cannot be a function of the wheel angle alone (the same
straight wheel drives north or east), so the regression is fitted, and used,
on the heading change per metre travelled, i.e. the path curvature:

    kappa(delta) = sum_k c_k delta^k           delta = wheel angle - offset [rad]
    theta_h     += kappa(delta) * l            l = v * dt
    dx = l cos(theta_h),  dy = l sin(theta_h)

`canspoofd calibrate` fits c_k by least squares against the GPS track. With
no fit in the profile, c_k come from Method I to third order, so Method II
still runs on an uncalibrated car: Method I turns sin(phi)/l radians per
metre of v, phi = delta/r.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from canspoofd.core.kinematics import Pose

DEGREE = 3


def default_coeffs(wheelbase_m: float, steering_ratio: float) -> tuple[float, ...]:
    """sin(d/r)/l = d/(r l) - d^3/(6 r^3 l) + O(d^5): Method I's heading change per metre of v."""
    r, wb = steering_ratio, wheelbase_m
    return (0.0, 1.0 / (r * wb), 0.0, -1.0 / (6.0 * r**3 * wb))


@dataclass(frozen=True, slots=True)
class RegressionModel:
    coeffs: tuple[float, ...]
    steering_offset_rad: float = 0.0

    name = "regression"

    def curvature_per_m(self, steering_wheel_rad: float) -> float:
        delta = steering_wheel_rad - self.steering_offset_rad
        total = 0.0
        for c in reversed(self.coeffs):  # Horner
            total = total * delta + c
        return total

    def motion(self, steering_wheel_rad: float) -> tuple[float, float]:
        """Method II drives along the heading: (1, kappa)."""
        return 1.0, self.curvature_per_m(steering_wheel_rad)

    def step(self, pose: Pose, speed_mps: float, steering_wheel_rad: float, dt_s: float) -> Pose:
        ds = speed_mps * dt_s  # the arc length l of the module's equations
        return Pose(
            pose.x_m + ds * math.cos(pose.heading_rad),
            pose.y_m + ds * math.sin(pose.heading_rad),
            pose.heading_rad + self.curvature_per_m(steering_wheel_rad) * ds,
        )
