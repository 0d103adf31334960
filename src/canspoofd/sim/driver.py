"""The driver and the car: the true trajectory of a synthetic drive.

The car is the project's own Method I model (``KinematicModel``) with the
profile's wheelbase, so a replay with the true ratio and offset reconstructs
it up to sensor noise and quantisation:

    x' = v cos(theta) cos(phi),  y' = v sin(theta) cos(phi),  theta' = v sin(phi) / l
    phi = (steering wheel angle - offset) / r

It is integrated by explicit Euler every ``STEP_S`` (5 ms). The driver steers
it along the route with pure pursuit,

    phi_cmd = atan(2 l sin(alpha) / L_d)     (Coulter, CMU-RI-TR-92-01, 1992)

alpha being the bearing of the goal point L_d ahead relative to the heading,
through the true steering ratio and a steering-wheel rate limit. The speed
follows the route's planned speed, a stop sign's braking curve and an
acceleration limit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from canspoofd.core.kinematics import KinematicModel, Pose
from canspoofd.sim.roads import BRAKE_PLAN_MPS2, PATH_DS_M, Route

STEP_S = 0.005
# Steps between two calls of ``drive``'s ``on_time``: one a simulated second.
STEPS_PER_S = round(1.0 / STEP_S)
# Longitudinal driver: comfortable values for a passenger car (urban driving
# studies put normal acceleration at 1-2 m/s^2 and braking at 2-3 m/s^2).
ACCEL_MAX_MPS2 = 2.0
BRAKE_MAX_MPS2 = 4.0
# Quick but human steering: parking manoeuvres reach 500-700 deg/s at the wheel.
STEERING_RATE_MAX_RADPS = math.radians(400.0)
ROAD_WHEEL_MAX_RAD = math.radians(34.0)
# The driver's small corrections on a straight road: Gauss-Markov at the wheel.
DRIVER_NOISE_SIGMA_RAD = math.radians(1.0)
DRIVER_NOISE_TAU_S = 1.5


@dataclass(frozen=True)
class Truth:
    """The car every STEP_S, relative time from the drive start."""

    time_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    steering_wheel_rad: np.ndarray  # what the sensor would read without noise (offset included)
    progress_m: np.ndarray  # distance along the route centre line
    road_wheel_rad: np.ndarray

    def at(self, t_s: float | np.ndarray, name: str) -> np.ndarray:
        values: np.ndarray = np.interp(t_s, self.time_s, getattr(self, name))
        return values

    def ground_velocity(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """East and north velocity of the reference point: v cos(phi) along the heading."""
        v = self.at(t_s, "speed_mps") * np.cos(self.at(t_s, "road_wheel_rad"))
        h = self.at(t_s, "heading_rad")
        return v * np.cos(h), v * np.sin(h)


def lookahead_m(speed_mps: float) -> float:
    """Pure pursuit's goal distance L_d: further ahead at speed, 5-30 m."""
    return min(max(0.6 * speed_mps + 4.0, 5.0), 30.0)


def drive(
    route: Route,
    model: KinematicModel,
    duration_s: float,
    rng: np.random.Generator,
    *,
    on_time: Callable[[float], None] | None = None,
) -> Truth:
    """``duration_s`` of driving along ``route``, from its start, by the car ``model``;
    ``on_time`` is told the seconds driven, each simulated second."""
    n = round(duration_s / STEP_S)
    r, offset, wheelbase = model.steering_ratio, model.steering_offset_rad, model.wheelbase_m
    pose = Pose(float(route.x_m[0]), float(route.y_m[0]), float(route.heading_rad[0]))
    speed = route.initial_speed_mps
    wheel = offset  # wheels straight
    idx = 0
    last = len(route.s_m) - 1
    stops = route.stops
    next_stop = 0
    dwell_left = 0.0
    driver_noise = 0.0
    noise_decay = math.exp(-STEP_S / DRIVER_NOISE_TAU_S)
    noise_drive = DRIVER_NOISE_SIGMA_RAD * math.sqrt(1.0 - noise_decay**2)
    noise = rng.standard_normal(n)
    out = np.empty((n + 1, 7))
    for k in range(n + 1):
        if on_time is not None and k % STEPS_PER_S == 0:
            on_time(k * STEP_S)
        # Progress: walk the nearest route sample forward, then project onto its tangent.
        dx, dy = pose.x_m - route.x_m[idx], pose.y_m - route.y_m[idx]
        best = dx * dx + dy * dy
        while idx < last:
            ex, ey = pose.x_m - route.x_m[idx + 1], pose.y_m - route.y_m[idx + 1]
            if ex * ex + ey * ey > best:
                break
            idx, best, dx, dy = idx + 1, ex * ex + ey * ey, ex, ey
        h_path = route.heading_rad[idx]
        along = dx * math.cos(h_path) + dy * math.sin(h_path)
        progress = float(route.s_m[idx]) + along
        # The planned speed between samples, so it falls smoothly rather than in 0.25 m stairs.
        j = min(max(idx + (1 if along >= 0.0 else -1), 0), last)
        w = min(abs(along) / PATH_DS_M, 1.0)
        planned = (1.0 - w) * route.planned_speed_mps[idx] + w * route.planned_speed_mps[j]
        phi = (wheel - offset) / r
        out[k] = (pose.x_m, pose.y_m, pose.heading_rad, speed, wheel, progress, phi)
        if k == n:
            break
        pose = model.step(pose, speed, wheel, STEP_S)

        # Longitudinal: the planned speed, a stop sign's braking curve, the acceleration limit.
        if dwell_left > 0.0:
            dwell_left -= STEP_S
            speed = 0.0
            if dwell_left <= 0.0:
                next_stop += 1
        else:
            allowed = float(planned)
            if next_stop < len(stops):
                gap = stops[next_stop].s_m - progress
                if gap < 1e-3 or (gap < 0.3 and speed < 0.02):
                    speed, dwell_left = 0.0, stops[next_stop].dwell_s
                    allowed = 0.0
                else:
                    allowed = min(allowed, math.sqrt(2.0 * BRAKE_PLAN_MPS2 * gap))
            if dwell_left <= 0.0:
                accel = ACCEL_MAX_MPS2 * (1.0 - speed / 60.0)  # less power to spare at speed
                speed = max(
                    min(allowed, speed + accel * STEP_S), speed - BRAKE_MAX_MPS2 * STEP_S, 0.0
                )

        # Lateral: pure pursuit on a point L_d ahead, through the true ratio and a rate limit.
        goal = min(idx + round(lookahead_m(speed) / PATH_DS_M), last)
        gx, gy = route.x_m[goal] - pose.x_m, route.y_m[goal] - pose.y_m
        dist = math.hypot(gx, gy)
        if dist > 0.5:
            alpha = math.atan2(gy, gx) - pose.heading_rad
            phi_cmd = math.atan2(2.0 * wheelbase * math.sin(alpha), dist)
        else:
            phi_cmd = 0.0
        phi_cmd = min(max(phi_cmd, -ROAD_WHEEL_MAX_RAD), ROAD_WHEEL_MAX_RAD)
        driver_noise = noise_decay * driver_noise + noise_drive * noise[k]
        target = r * phi_cmd + offset + (driver_noise if speed > 0.5 else 0.0)
        step = STEERING_RATE_MAX_RADPS * STEP_S
        wheel += min(max(target - wheel, -step), step)
    t = np.arange(n + 1) * STEP_S
    return Truth(t, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4], out[:, 5], out[:, 6])
