"""Synthetic drives: a candump -L log, an NMEA file and the ground truth.

The car is the project's own Method I model (``KinematicModel``) with the
profile's wheelbase, so a replay with the true ratio and offset reconstructs
it up to sensor noise and quantisation:

    x' = v cos(theta) cos(phi),  y' = v sin(theta) cos(phi),  theta' = v sin(phi) / l
    phi = (steering wheel angle - offset) / r

It is integrated by explicit Euler every ``STEP_S`` (5 ms). A driver steers
it along a road (urban grid or highway) with pure pursuit,

    phi_cmd = atan(2 l sin(alpha) / L_d)     (Coulter, CMU-RI-TR-92-01, 1992)

alpha being the bearing of the goal point L_d ahead relative to the heading,
through the true steering ratio and a steering-wheel rate limit. The speed
follows a profile bounded by the street's limit, by a lateral acceleration
limit in bends (v <= sqrt(a_lat / |kappa|)), by comfortable braking ahead of
bends and stop signs, and by an acceleration limit.

The GPS is the truth at the receiver's epochs plus receiver noise, after
the attack (if any) has been applied: a spoofer controls what the receiver
computes, not the receiver's own noise. Everything random comes from one
seed, so the same arguments give byte-identical files.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools.database
import numpy as np

from canspoofd import __version__
from canspoofd.core.decode import encode_speed_and_steering, load_dbc
from canspoofd.core.kinematics import KinematicModel, Pose
from canspoofd.core.nmea import format_fix, format_sentence
from canspoofd.model.geo import LocalFrame, heading_to_course_deg
from canspoofd.model.profile import VehicleProfile
from canspoofd.sim.attacks import mirror_about_line, mirror_vector

DEFAULT_START_TIME = 1767225600.0  # 2026-01-01T00:00:00Z
# Dearborn, Michigan: where the paper's Ford (and the OpenXC trace) drove.
DEFAULT_ORIGIN = (42.3000, -83.2300)
SCENARIOS = ("urban", "highway")
ATTACKS = ("none", "turn", "jump", "drift", "freeze", "delay", "push", "dropout")
STEP_S = 0.005
PATH_DS_M = 0.25

# Longitudinal driver: comfortable values for a passenger car (urban driving
# studies put normal acceleration at 1-2 m/s^2 and braking at 2-3 m/s^2).
ACCEL_MAX_MPS2 = 2.0
BRAKE_PLAN_MPS2 = 2.0
BRAKE_MAX_MPS2 = 4.0
# Lateral acceleration drivers accept in turns; 2.5 m/s^2 puts a 10 m
# intersection corner at 5 m/s, the speed drivers actually take it at.
LAT_ACCEL_URBAN_MPS2 = 2.5
LAT_ACCEL_HIGHWAY_MPS2 = 2.0
# Quick but human steering: parking manoeuvres reach 500-700 deg/s at the wheel.
STEERING_RATE_MAX_RADPS = math.radians(400.0)
ROAD_WHEEL_MAX_RAD = math.radians(34.0)
# The driver's small corrections on a straight road: Gauss-Markov at the wheel.
DRIVER_NOISE_SIGMA_RAD = math.radians(1.0)
DRIVER_NOISE_TAU_S = 1.5

# Receiver noise (a typical single-frequency automotive receiver, open sky):
# a slowly wandering bias per axis (multipath, ionosphere, ephemeris) and a
# white part, the Doppler velocity much better than the position.
GPS_BIAS_SIGMA_M = 1.2
GPS_BIAS_TAU_S = 45.0
GPS_WHITE_SIGMA_M = 0.4
GPS_VELOCITY_SIGMA_MPS = 0.08

# Wheel-speed and steering-angle sensor noise, before DBC quantisation.
SPEED_NOISE_SIGMA_KPH = 0.03
STEERING_NOISE_SIGMA_DEG = 0.05
# Wheel-speed sensors lose the tooth signal at a crawl; below this CAN says 0.
SPEED_SENSOR_MIN_MPS = 0.05
# Arbitration and driver latency on the receive timestamps.
CAN_JITTER_SIGMA_S = 150e-6
CAN_JITTER_MAX_S = 500e-6

Progress = Callable[[str], None]


# -- configuration ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AttackSpec:
    """What the spoofer does to the GPS. ``start_s`` counts from the drive start.

    ``duration_s`` None lasts to the end of the drive; for ``dropout`` the
    window is ``dropout_s`` long unless ``duration_s`` is given. ``delay_s`` is
    the time shift of both ``delay`` (the truth that long ago) and ``push``
    (a time push: the truth that long ahead, where the car will be).
    """

    kind: str = "none"
    start_s: float = 60.0
    duration_s: float | None = None
    jump_m: float = 50.0
    drift_mps: float = 1.0
    delay_s: float = 3.0
    dropout_s: float = 30.0

    def params(self) -> dict[str, Any]:
        common: dict[str, Any] = {
            "attack_start_s": self.start_s,
            "attack_duration_s": self.duration_s,
        }
        extra = {
            "jump": {"jump_m": self.jump_m, "direction": "left of the true heading at onset"},
            "drift": {
                "drift_mps": self.drift_mps,
                "direction": "left of the true heading at onset",
            },
            "delay": {"delay_s": self.delay_s},
            "push": {"push_s": self.delay_s},
            "dropout": {"dropout_s": self.dropout_s},
            "freeze": {"reports": "the last pre-attack fix repeated, speed 0"},
            "turn": {"mirror": "true future track mirrored about the road line at the first turn"},
        }
        return {**common, **extra.get(self.kind, {})}


@dataclass(frozen=True, slots=True)
class SimConfig:
    scenario: str = "urban"
    duration_s: float = 180.0
    seed: int = 1
    gps_rate_hz: float = 5.0
    start_time: float = DEFAULT_START_TIME
    origin_lat_deg: float = DEFAULT_ORIGIN[0]
    origin_lon_deg: float = DEFAULT_ORIGIN[1]
    # None: the profile's ratio (the car is exactly what the profile claims).
    true_steering_ratio: float | None = None
    true_steering_offset_deg: float = 0.0
    # CAN speed = true speed * (1 + error): a worn tyre or a wrong wheel size.
    speed_scale_error: float = 0.0
    gps_noise_scale: float = 1.0
    sensor_noise_scale: float = 1.0
    interface: str = "vcan0"
    attack: AttackSpec = field(default_factory=AttackSpec)

    def validate(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(
                f"scenario must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}"
            )
        if self.attack.kind not in ATTACKS:
            raise ValueError(
                f"attack must be one of {', '.join(ATTACKS)}, got {self.attack.kind!r}"
            )
        if not 1.0 <= self.gps_rate_hz <= 10.0:
            raise ValueError(f"--gps-rate must be within 1-10 Hz, got {self.gps_rate_hz}")
        if not self.duration_s >= 5.0:
            raise ValueError(f"--duration must be at least 5 s, got {self.duration_s}")
        if self.attack.kind != "none" and not 0.0 <= self.attack.start_s < self.duration_s:
            raise ValueError(
                f"--attack-start {self.attack.start_s} s is not inside the "
                f"{self.duration_s} s drive"
            )
        if self.true_steering_ratio is not None and not self.true_steering_ratio > 0:
            raise ValueError("--true-steering-ratio must be positive")
        if not self.speed_scale_error > -1.0:
            raise ValueError("--speed-scale-error must be above -1")


# -- the road -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Piece:
    length_m: float
    curvature_per_m: float  # positive turns left
    speed_limit_mps: float


@dataclass(frozen=True, slots=True)
class Stop:
    s_m: float
    dwell_s: float


@dataclass(frozen=True, slots=True)
class Turn:
    """A bend of the route: an intersection corner (urban) or a curve (highway)."""

    s_start_m: float
    s_end_m: float
    angle_rad: float  # positive = left


@dataclass(frozen=True)
class Route:
    """The road centre line sampled every PATH_DS_M, and the speed the driver plans on it."""

    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_per_m: np.ndarray
    planned_speed_mps: np.ndarray
    stops: tuple[Stop, ...]
    turns: tuple[Turn, ...]
    initial_speed_mps: float


def _urban_pieces(
    rng: np.random.Generator, length_m: float
) -> tuple[list[_Piece], list[Stop], list[Turn], float]:
    """A grid of streets 100-200 m apart; at each intersection go straight or turn.

    Street spacings are drawn the first time the route reaches them, so the
    grid is unbounded and still the same for a given seed.
    """
    coords: list[dict[int, float]] = [{0: 0.0}, {0: 0.0}]  # x of N-S streets, y of E-W streets
    steps = ((1, 0), (0, 1), (-1, 0), (0, -1))  # E, N, W, S: heading = index * 90 deg
    cell = [0, 0]
    direction = 0
    pieces: list[_Piece] = []
    stops = [Stop(0.0, float(rng.uniform(1.0, 2.0)))]  # parked at a stop line when the log starts
    turns: list[Turn] = []
    s = 0.0
    consumed = 0.0  # block length already used by the corner arc at its start
    straight_run = 0
    while s < length_m:
        axis = 0 if steps[direction][0] else 1
        sign = steps[direction][axis]
        here = cell[axis]
        there = here + sign
        if there not in coords[axis]:
            coords[axis][there] = coords[axis][here] + sign * float(rng.uniform(100.0, 200.0))
        block = abs(coords[axis][there] - coords[axis][here])
        cell[axis] = there
        # At the intersection ahead: mostly straight, but a few blocks at most before a turn.
        draw = rng.random()
        if straight_run >= 3:
            action = 1 if draw < 0.5 else -1
        else:
            action = 0 if draw < 0.45 else (1 if draw < 0.725 else -1)
        radius = float(rng.uniform(8.0, 12.0)) if action else 0.0
        limit = float(rng.uniform(12.0, 15.0))
        straight = block - consumed - radius
        pieces.append(_Piece(straight, 0.0, limit))
        s += straight
        if rng.random() < 0.2:  # a stop sign: the stop line is a little before the corner
            stops.append(Stop(s - (1.0 if action else 8.0), float(rng.uniform(1.5, 3.0))))
        if action:
            arc = radius * math.pi / 2.0
            pieces.append(_Piece(arc, action / radius, limit))
            turns.append(Turn(s, s + arc, action * math.pi / 2.0))
            s += arc
            direction = (direction + action) % 4
            straight_run = 0
        else:
            straight_run += 1
        consumed = radius
    return pieces, stops, turns, 0.0


def _highway_pieces(
    rng: np.random.Generator, length_m: float
) -> tuple[list[_Piece], list[Stop], list[Turn], float]:
    """Long straights and gentle curves (radius 500-1500 m, 8-30 deg), 25-30 m/s limits."""
    pieces: list[_Piece] = []
    turns: list[Turn] = []
    heading0 = float(rng.uniform(-math.pi, math.pi))
    s = 0.0
    while s < length_m:
        limit = float(rng.uniform(25.0, 30.0))
        straight = float(rng.uniform(300.0, 900.0))
        pieces.append(_Piece(straight, 0.0, limit))
        s += straight
        radius = float(rng.uniform(500.0, 1500.0))
        angle = math.radians(float(rng.uniform(8.0, 30.0))) * (1 if rng.random() < 0.5 else -1)
        arc = radius * abs(angle)
        pieces.append(_Piece(arc, math.copysign(1.0 / radius, angle), limit))
        turns.append(Turn(s, s + arc, angle))
        s += arc
    return pieces, [], turns, heading0


def build_route(scenario: str, rng: np.random.Generator, length_m: float) -> Route:
    if scenario == "urban":
        pieces, stops, turns, heading0 = _urban_pieces(rng, length_m)
        lat_accel = LAT_ACCEL_URBAN_MPS2
    else:
        pieces, stops, turns, heading0 = _highway_pieces(rng, length_m)
        lat_accel = LAT_ACCEL_HIGHWAY_MPS2
    xs, ys, hs, ks, limits = (
        [0.0],
        [0.0],
        [heading0],
        [pieces[0].curvature_per_m],
        [pieces[0].speed_limit_mps],
    )
    x, y, h = 0.0, 0.0, heading0
    carry = 0.0  # distance into the current piece where its first sample falls
    for piece in pieces:
        u = np.arange(carry, piece.length_m, PATH_DS_M)[1 if carry == 0.0 else 0 :]
        k = piece.curvature_per_m
        if k == 0.0:
            px, py, ph = x + u * math.cos(h), y + u * math.sin(h), np.full(u.shape, h)
        else:  # exact arc
            ph = h + k * u
            px = x + (np.sin(ph) - math.sin(h)) / k
            py = y - (np.cos(ph) - math.cos(h)) / k
        xs.extend(px.tolist())
        ys.extend(py.tolist())
        hs.extend(ph.tolist())
        ks.extend([k] * len(u))
        limits.extend([piece.speed_limit_mps] * len(u))
        end = piece.length_m
        if k == 0.0:
            x, y = x + end * math.cos(h), y + end * math.sin(h)
        else:
            x, y = (
                x + (math.sin(h + k * end) - math.sin(h)) / k,
                y - (math.cos(h + k * end) - math.cos(h)) / k,
            )
            h = h + k * end
        last = float(u[-1]) if len(u) else carry - PATH_DS_M
        carry = last + PATH_DS_M - piece.length_m
    n = len(xs)
    s = np.arange(n) * PATH_DS_M
    curvature = np.array(ks)
    speed = np.minimum(np.array(limits), np.sqrt(lat_accel / np.maximum(np.abs(curvature), 1e-9)))
    # Brake for bends in time: backward pass v_i <= sqrt(v_{i+1}^2 + 2 b ds); stop at the end.
    speed[-1] = 0.0
    for i in range(n - 2, -1, -1):
        speed[i] = min(speed[i], math.sqrt(speed[i + 1] ** 2 + 2.0 * BRAKE_PLAN_MPS2 * PATH_DS_M))
    initial = 0.0 if stops else float(speed[0])
    return Route(
        s,
        np.array(xs),
        np.array(ys),
        np.array(hs),
        curvature,
        speed,
        tuple(stops),
        tuple(turns),
        initial,
    )


# -- the car ------------------------------------------------------------------------------------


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
        return np.interp(t_s, self.time_s, getattr(self, name))

    def ground_velocity(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """East and north velocity of the reference point: v cos(phi) along the heading."""
        v = self.at(t_s, "speed_mps") * np.cos(self.at(t_s, "road_wheel_rad"))
        h = self.at(t_s, "heading_rad")
        return v * np.cos(h), v * np.sin(h)


def _lookahead_m(speed_mps: float) -> float:
    return min(max(0.6 * speed_mps + 4.0, 5.0), 30.0)


def drive(
    route: Route, model: KinematicModel, duration_s: float, rng: np.random.Generator
) -> Truth:
    n = int(round(duration_s / STEP_S))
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
        goal = min(idx + int(round(_lookahead_m(speed) / PATH_DS_M)), last)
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


# -- CAN ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CanFrame:
    time_us: int
    frame_id: int
    data: bytes


# Traffic the detector must ignore: (frame id, period s) not in the demo DBC, (DBC name, period s).
_UNKNOWN_IDS = ((0x2F8, 0.05), (0x6A1, 1.0))  # wheel speeds, a slow status: not in the demo DBC
_DBC_TRAFFIC = (("ENGINE_DATA", 0.02), ("BRAKE_STATUS", 0.04), ("BODY_STATUS", 0.2))
SPEED_PERIOD_S = 0.02
STEERING_PERIOD_S = 0.01


def _stamps(rng: np.random.Generator, duration_s: float, period_s: float) -> np.ndarray:
    """Periodic receive times with a random phase and small arbitration jitter."""
    nominal = rng.uniform(0.0, period_s) + np.arange(0.0, duration_s, period_s)
    nominal = nominal[nominal < duration_s]
    jitter = np.clip(
        rng.normal(0.0, CAN_JITTER_SIGMA_S, nominal.shape), -CAN_JITTER_MAX_S, CAN_JITTER_MAX_S
    )
    return np.clip(nominal + jitter, 0.0, duration_s - 1e-6)


def _rpm(speed_mps: np.ndarray) -> np.ndarray:
    """A six-speed automatic: overall ratios over a 0.32 m tyre, shifting by speed."""
    overall = np.array([14.0, 8.6, 5.6, 4.2, 3.2, 2.6])
    upshift = np.array([4.5, 8.5, 13.0, 17.5, 23.0])
    gear = np.searchsorted(upshift, speed_mps)
    rpm = speed_mps / 0.32 * overall[gear] * 60.0 / (2.0 * math.pi)
    return np.maximum(rpm, 720.0)


def can_frames(
    truth: Truth,
    profile: VehicleProfile,
    db: cantools.database.Database,
    cfg: SimConfig,
    rng: np.random.Generator,
    start_us: int,
) -> list[CanFrame]:
    """Every frame of the drive, time-sorted: speed and steering through the profile, plus traffic."""
    noise = cfg.sensor_noise_scale
    frames: list[CanFrame] = []

    def add(times: np.ndarray, frame_id: int, payloads: Sequence[bytes]) -> None:
        for t, data in zip(times, payloads):
            frames.append(CanFrame(start_us + int(round(float(t) * 1e6)), frame_id, data))

    speed_msg = db.get_message_by_name(profile.speed.message)
    steer_msg = db.get_message_by_name(profile.steering.message)
    speed_names = {s.name for s in speed_msg.signals}
    steer_names = {s.name for s in steer_msg.signals}

    times = _stamps(rng, cfg.duration_s, SPEED_PERIOD_S)
    speed = truth.at(times, "speed_mps") * (1.0 + cfg.speed_scale_error)
    moving = speed >= SPEED_SENSOR_MIN_MPS
    speed = np.where(
        moving,
        np.maximum(speed + rng.normal(0.0, SPEED_NOISE_SIGMA_KPH / 3.6 * noise, times.shape), 0.0),
        0.0,
    )
    payloads = []
    for i, v in enumerate(speed):
        extra = {k: val for k, val in (("COUNTER", i % 16), ("SPEED_VALID", 1)) if k in speed_names}
        payloads.append(encode_speed_and_steering(db, profile, speed_mps=float(v), extra=extra)[1])
    add(times, speed_msg.frame_id, payloads)

    times = _stamps(rng, cfg.duration_s, STEERING_PERIOD_S)
    wheel = truth.at(times, "steering_wheel_rad") + rng.normal(
        0.0, math.radians(STEERING_NOISE_SIGMA_DEG) * noise, times.shape
    )
    rate_dps = np.degrees(
        np.interp(times, truth.time_s, np.gradient(truth.steering_wheel_rad, STEP_S))
    )
    # STEER_RATE is in the wheel's own sign convention, like STEER_ANGLE.
    rate_sign = 1.0 if profile.steering.positive == "left" else -1.0
    payloads = []
    for i, (a, rate) in enumerate(zip(wheel, rate_dps)):
        extra = {
            k: val
            for k, val in (("COUNTER", i % 16), ("STEER_RATE", round(rate_sign * rate)))
            if k in steer_names
        }
        payloads.append(
            encode_speed_and_steering(db, profile, steering_wheel_rad=float(a), extra=extra)[1]
        )
    add(times, steer_msg.frame_id, payloads)

    known = {m.name: m for m in db.messages}
    accel = np.gradient(truth.speed_mps, STEP_S)
    for name, period in _DBC_TRAFFIC:
        message = known.get(name)
        if message is None or message.frame_id in (speed_msg.frame_id, steer_msg.frame_id):
            continue
        times = _stamps(rng, cfg.duration_s, period)
        v = truth.at(times, "speed_mps")
        a = np.interp(times, truth.time_s, accel)
        if name == "ENGINE_DATA":
            rpm = _rpm(v) + rng.normal(0.0, 8.0, times.shape)
            # Throttle: rolling and air drag at cruise plus what the acceleration needs.
            throttle = np.where(
                a > -0.3,
                np.clip(6.0 + 0.4 * v + 0.00035 * v**3 + 18.0 * np.maximum(a, 0.0), 0.0, 100.0),
                0.0,
            )
            throttle = np.where(v < 0.05, 0.0, throttle)
            coolant = 88.0 + 2.0 * np.sin(times / 97.0)
            fields = [
                {"ENGINE_RPM": float(x), "THROTTLE_PCT": float(y), "COOLANT_TEMP": round(float(z))}
                for x, y, z in zip(rpm, throttle, coolant)
            ]
        elif name == "BRAKE_STATUS":
            braking = (a < -0.4) | (v < 0.05)
            pressure = np.where(v < 0.05, 12.0, np.maximum(-a, 0.0) * 11.0) * braking
            fields = [
                {"BRAKE_PRESSED": int(b), "BRAKE_PRESSURE": float(p)}
                for b, p in zip(braking, pressure)
            ]
        else:  # BODY_STATUS
            fields = [{"DOORS_LOCKED": 1, "HEADLIGHTS": 0} for _ in times]
        names = {s.name for s in message.signals}
        add(
            times,
            message.frame_id,
            [
                message.encode(
                    {k: val for k, val in f.items() if k in names}, scaling=True, strict=False
                )
                for f in fields
            ],
        )

    taken = {m.frame_id for m in db.messages}
    for frame_id, period in _UNKNOWN_IDS:
        if frame_id in taken:
            continue
        times = _stamps(rng, cfg.duration_s, period)
        if frame_id == 0x2F8:  # four wheel speeds, 0.01 km/h, little-endian, as many cars send them
            v = truth.at(times, "speed_mps") * 3.6
            wheels = np.clip(
                np.round(v[:, None] * 100.0 + rng.normal(0.0, 2.0, (len(times), 4))), 0, 65535
            )
            wheels = np.where(v[:, None] > 0.2, wheels, 0)
            payloads = [b"".join(int(w).to_bytes(2, "little") for w in row) for row in wheels]
        else:
            payloads = [
                bytes([0x12, 0x00, 0x3C, 0x01, 0x00, 0x00, i % 256, 0xA5])
                for i in range(len(times))
            ]
        add(times, frame_id, payloads)
    frames.sort(key=lambda f: (f.time_us, f.frame_id))
    return frames


def candump_line(frame: CanFrame, interface: str) -> str:
    seconds, micros = divmod(frame.time_us, 1_000_000)
    width = 8 if frame.frame_id > 0x7FF else 3
    return f"({seconds}.{micros:06d}) {interface} {frame.frame_id:0{width}X}#{frame.data.hex().upper()}"


# -- GPS ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GpsTrack:
    """The receiver's epochs: what it reports (after the attack, before noise) and what it prints."""

    time_s: np.ndarray  # relative to the drive start
    x_m: np.ndarray  # reported, noise-free (NaN while without fix)
    y_m: np.ndarray
    valid: np.ndarray
    lines: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class AttackWindow:
    kind: str
    start_s: float  # relative; for `turn` when the mirrored turn begins
    end_s: float
    detail: dict[str, Any]


def _epochs(cfg: SimConfig) -> np.ndarray:
    """Epoch times on the UTC centisecond grid NMEA can express, from the drive start."""
    start_cs = math.ceil(round(cfg.start_time * 100.0, 6))
    offset_s = start_cs / 100.0 - cfg.start_time
    k = np.arange(0, int(cfg.duration_s * cfg.gps_rate_hz) + 2)
    cs = start_cs + np.round(k * 100.0 / cfg.gps_rate_hz).astype(np.int64)
    rel = (cs - start_cs) / 100.0 + offset_s
    return rel[rel < cfg.duration_s]


def _left_of(heading_rad: float) -> tuple[float, float]:
    return -math.sin(heading_rad), math.cos(heading_rad)


def attack_window(cfg: SimConfig, truth: Truth, route: Route) -> AttackWindow | None:
    attack = cfg.attack
    if attack.kind == "none":
        return None
    start = attack.start_s
    detail: dict[str, Any] = {}
    if attack.kind == "turn":
        # The first bend whose approach starts after attack-start; mirror from just before
        # the car starts steering into it (pure pursuit looks L_d ahead), on the straight.
        for turn in route.turns:
            approach = (
                turn.s_start_m
                - _lookahead_m(float(np.interp(turn.s_start_m, route.s_m, route.planned_speed_mps)))
                - 3.0
            )
            reached = np.nonzero(truth.progress_m >= approach)[0]
            if len(reached) and truth.time_s[reached[0]] >= attack.start_s:
                start = float(truth.time_s[reached[0]])
                i = int(np.searchsorted(route.s_m, turn.s_start_m))
                detail = {
                    "line_heading_rad": float(route.heading_rad[max(i - 1, 0)]),
                    "true_turn": "left" if turn.angle_rad > 0 else "right",
                    "true_turn_deg": round(math.degrees(turn.angle_rad), 2),
                }
                break
        else:
            raise ValueError(
                f"no turn of the route starts after --attack-start {attack.start_s} s: "
                "start the attack earlier or make the drive longer"
            )
    duration = attack.duration_s
    if attack.kind == "dropout" and duration is None:
        duration = attack.dropout_s
    end = cfg.duration_s if duration is None else min(start + duration, cfg.duration_s)
    if attack.kind in ("jump", "drift"):
        detail = {"heading_at_onset_rad": float(truth.at(start, "heading_rad"))}
    return AttackWindow(attack.kind, start, end, detail)


def gps_track(
    truth: Truth,
    cfg: SimConfig,
    window: AttackWindow | None,
    frame: LocalFrame,
    rng: np.random.Generator,
) -> GpsTrack:
    t = _epochs(cfg)
    x, y = truth.at(t, "x_m"), truth.at(t, "y_m")
    ve, vn = truth.ground_velocity(t)
    valid = np.ones(t.shape, dtype=bool)
    frozen = np.zeros(t.shape, dtype=bool)
    if window is not None:
        on = (t >= window.start_s) & (t < window.end_s)
        kind, t0 = window.kind, window.start_s
        if kind in ("jump", "drift"):
            ux, uy = _left_of(window.detail["heading_at_onset_rad"])
            if kind == "jump":
                x, y = x + on * cfg.attack.jump_m * ux, y + on * cfg.attack.jump_m * uy
            else:
                grow = on * cfg.attack.drift_mps * (t - t0)
                x, y = x + grow * ux, y + grow * uy
                # A careful spoofer keeps the Doppler velocity consistent with the drift.
                ve, vn = ve + on * cfg.attack.drift_mps * ux, vn + on * cfg.attack.drift_mps * uy
        elif kind in ("delay", "push"):
            # delay: the truth delay_s ago; push (the receiver's clock pushed forward): where the
            # car will be delay_s later.
            shift = cfg.attack.delay_s if kind == "push" else -cfg.attack.delay_s
            source = np.clip(t + shift, 0.0, truth.time_s[-1])
            sve, svn = truth.ground_velocity(source)
            x = np.where(on, truth.at(source, "x_m"), x)
            y = np.where(on, truth.at(source, "y_m"), y)
            ve, vn = np.where(on, sve, ve), np.where(on, svn, vn)
        elif kind == "turn":
            # Mirror about the road line through the car at onset (canspoofd.sim.attacks).
            h = window.detail["line_heading_rad"]
            x0, y0 = float(truth.at(t0, "x_m")), float(truth.at(t0, "y_m"))
            mx, my = mirror_about_line(x, y, x0, y0, h)
            mve, mvn = mirror_vector(ve, vn, h)
            x, y = np.where(on, mx, x), np.where(on, my, y)
            ve, vn = np.where(on, mve, ve), np.where(on, mvn, vn)
        elif kind == "freeze":
            frozen = on
        elif kind == "dropout":
            valid = ~on

    gn = cfg.gps_noise_scale
    n = len(t)
    dt_s = np.diff(t, prepend=t[0] - 1.0 / cfg.gps_rate_hz)
    decay = np.exp(-dt_s / GPS_BIAS_TAU_S)
    bias = np.empty((n, 2))
    b = rng.normal(0.0, GPS_BIAS_SIGMA_M, 2)
    drive_noise = rng.standard_normal((n, 2))
    for i in range(n):
        b = decay[i] * b + GPS_BIAS_SIGMA_M * math.sqrt(1.0 - decay[i] ** 2) * drive_noise[i]
        bias[i] = b
    white = rng.normal(0.0, GPS_WHITE_SIGMA_M, (n, 2))
    vel_noise = rng.normal(0.0, GPS_VELOCITY_SIGMA_MPS, (n, 2))
    hdop_noise = rng.standard_normal(n)
    sat_draw = rng.random(n)
    sat_step = rng.choice([-1, 1], n)

    lines: list[str] = []
    satellites = int(rng.integers(9, 12))
    hdop = 0.95
    last_fix: tuple[float, float, float] | None = None  # lat, lon, course
    utc0 = cfg.start_time
    for i in range(n):
        utc = round(utc0 + float(t[i]), 2)
        # Sky geometry changes slowly: a satellite rises or sets every half minute or so.
        if sat_draw[i] < dt_s[i] / 30.0:
            satellites = min(max(satellites + int(sat_step[i]), 8), 12)
        hdop = min(max(hdop + 0.02 * hdop_noise[i] - 0.01 * (hdop - 0.95), 0.8), 1.2)
        hdop_shown = min(max(hdop + 0.15 * (10 - satellites) / 2.0, 0.8), 1.2)
        if not valid[i]:
            lines.extend(no_fix_sentences(utc))
            continue
        if frozen[i] and last_fix is not None:
            lat, lon, course = last_fix
            lines.extend(
                format_fix(
                    utc,
                    lat,
                    lon,
                    speed_mps=0.0,
                    course_deg=course,
                    satellites=satellites,
                    hdop=hdop_shown,
                )
            )
            continue
        ex = x[i] + gn * (bias[i, 0] + white[i, 0])
        ny = y[i] + gn * (bias[i, 1] + white[i, 1])
        lat, lon = frame.to_latlon(float(ex), float(ny))
        vx, vy = ve[i] + gn * vel_noise[i, 0], vn[i] + gn * vel_noise[i, 1]
        speed = math.hypot(vx, vy)
        course = heading_to_course_deg(math.atan2(vy, vx))
        lines.extend(
            format_fix(
                utc,
                lat,
                lon,
                speed_mps=speed,
                course_deg=course,
                satellites=satellites,
                hdop=hdop_shown,
            )
        )
        last_fix = (lat, lon, course)
    x_out = np.where(valid, x, np.nan)
    y_out = np.where(valid, y, np.nan)
    if frozen.any():
        first = int(np.argmax(frozen))
        if first > 0:
            x_out = np.where(frozen, x_out[first - 1], x_out)
            y_out = np.where(frozen, y_out[first - 1], y_out)
    return GpsTrack(t, x_out, y_out, valid, tuple(lines))


def no_fix_sentences(utc: float, talker: str = "GP") -> list[str]:
    """What a receiver that lost its fix keeps sending: RMC status V, GGA quality 0 (u-blox style)."""
    stamp = dt.datetime.fromtimestamp(utc, tz=dt.UTC)
    hhmmss = stamp.strftime("%H%M%S") + f".{stamp.microsecond // 10000:02d}"
    rmc = f"{talker}RMC,{hhmmss},V,,,,,,,{stamp.strftime('%d%m%y')},,,N"
    gga = f"{talker}GGA,{hhmmss},,,,,0,00,99.9,,,,,,"
    return [format_sentence(rmc), format_sentence(gga)]


# -- the whole drive ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Drive:
    config: SimConfig
    profile: VehicleProfile
    route: Route
    truth: Truth
    frame: LocalFrame
    frames: tuple[CanFrame, ...]
    gps: GpsTrack
    attack: AttackWindow | None

    @property
    def true_steering_ratio(self) -> float:
        return self.config.true_steering_ratio or self.profile.steering_ratio

    def can_lines(self) -> list[str]:
        return [candump_line(f, self.config.interface) for f in self.frames]

    def metadata(self, *, command: Sequence[str], profile_path: str) -> dict[str, Any]:
        cfg, truth = self.config, self.truth
        per_id: dict[str, int] = {}
        for f in self.frames:
            key = f"0x{f.frame_id:03X}"
            per_id[key] = per_id.get(key, 0) + 1
        attack: dict[str, Any] = {
            "kind": cfg.attack.kind,
            "start_time": None,
            "end_time": None,
            "params": cfg.attack.params() if cfg.attack.kind != "none" else {},
        }
        if self.attack is not None:
            attack.update(
                start_time=round(cfg.start_time + self.attack.start_s, 3),
                end_time=round(cfg.start_time + self.attack.end_s, 3),
                start_offset_s=round(self.attack.start_s, 3),
            )
            attack["params"].update(
                {
                    k: (round(v, 6) if isinstance(v, float) else v)
                    for k, v in self.attack.detail.items()
                }
            )
        seconds = np.arange(0.0, cfg.duration_s + 1e-9, 1.0)
        rows = []
        for t in seconds:
            lat, lon = self.frame.to_latlon(float(truth.at(t, "x_m")), float(truth.at(t, "y_m")))
            rows.append(
                [
                    round(cfg.start_time + float(t), 3),
                    round(lat, 7),
                    round(lon, 7),
                    round(float(truth.at(t, "speed_mps")), 3),
                    round(heading_to_course_deg(float(truth.at(t, "heading_rad"))), 2),
                    round(math.degrees(float(truth.at(t, "steering_wheel_rad"))), 2),
                ]
            )
        turns = []
        for turn in self.route.turns:
            hit = np.nonzero(truth.progress_m >= turn.s_start_m)[0]
            if len(hit):
                turns.append(
                    {
                        "time": round(cfg.start_time + float(truth.time_s[hit[0]]), 3),
                        "direction": "left" if turn.angle_rad > 0 else "right",
                        "angle_deg": round(math.degrees(turn.angle_rad), 2),
                    }
                )
        stopped = truth.speed_mps == 0.0
        starts = np.nonzero(stopped[1:] & ~stopped[:-1])[0] + 1
        return {
            "generator": f"canspoofd {__version__} simulate",
            "command": shlex.join(command),
            "seed": cfg.seed,
            "scenario": cfg.scenario,
            "duration_s": cfg.duration_s,
            "start_time": cfg.start_time,
            "origin": {"lat": cfg.origin_lat_deg, "lon": cfg.origin_lon_deg},
            # A path relative to the repository root, as canspoofd.data reads it.
            "profile": profile_path,
            "vehicle": {
                "name": self.profile.name,
                "wheelbase_m": self.profile.wheelbase_m,
                "steering_ratio": self.profile.steering_ratio,
            },
            "true_steering_ratio": self.true_steering_ratio,
            "true_steering_offset_deg": cfg.true_steering_offset_deg,
            "speed_scale_error": cfg.speed_scale_error,
            "gps_noise_scale": cfg.gps_noise_scale,
            "sensor_noise_scale": cfg.sensor_noise_scale,
            "attack": attack,
            "can": {"interface": cfg.interface, "frames": len(self.frames), "per_id": per_id},
            "gps": {
                "rate_hz": cfg.gps_rate_hz,
                "epochs": len(self.gps.time_s),
                "no_fix_epochs": int((~self.gps.valid).sum()),
            },
            "route": {
                "length_m": round(float(truth.progress_m[-1]), 1),
                "turns": turns,
                "stops": [round(cfg.start_time + float(truth.time_s[i]), 3) for i in starts],
            },
            "truth": {
                "fields": ["time", "lat", "lon", "speed_mps", "course_deg", "steering_wheel_deg"],
                "rate_hz": 1.0,
                "rows": rows,
            },
        }


def simulate(cfg: SimConfig, profile: VehicleProfile, *, progress: Progress | None = None) -> Drive:
    cfg.validate()
    say = progress or (lambda _msg: None)
    route_rng, drive_rng, can_rng, gps_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(4)
    )
    top_speed = 15.0 if cfg.scenario == "urban" else 30.0
    route = build_route(cfg.scenario, route_rng, cfg.duration_s * top_speed + 300.0)
    ratio = cfg.true_steering_ratio or profile.steering_ratio
    model = KinematicModel(profile.wheelbase_m, ratio, math.radians(cfg.true_steering_offset_deg))
    say(f"driving {cfg.duration_s:g} s on a {route.s_m[-1] / 1000.0:.1f} km {cfg.scenario} route")
    truth = drive(route, model, cfg.duration_s, drive_rng)
    frame = LocalFrame(cfg.origin_lat_deg, cfg.origin_lon_deg)
    window = attack_window(cfg, truth, route)
    say("encoding CAN frames")
    db = load_dbc(profile.dbc_path, strict=profile.dbc_strict)
    frames = can_frames(truth, profile, db, cfg, can_rng, int(round(cfg.start_time * 1e6)))
    say("writing GPS epochs")
    gps = gps_track(truth, cfg, window, frame, gps_rng)
    return Drive(cfg, profile, route, truth, frame, tuple(frames), gps, window)


def reproduce_command(cfg: SimConfig, *, profile_path: str, out: str) -> list[str]:
    """Every option spelled out, so a later change of default cannot change the drive."""
    a = cfg.attack
    cmd = [
        "canspoofd",
        "simulate",
        "--out",
        out,
        "--profile",
        profile_path,
        "--scenario",
        cfg.scenario,
        "--duration",
        f"{cfg.duration_s:g}",
        "--seed",
        str(cfg.seed),
        "--gps-rate",
        f"{cfg.gps_rate_hz:g}",
        "--start-time",
        repr(cfg.start_time),
        "--origin",
        f"{cfg.origin_lat_deg!r},{cfg.origin_lon_deg!r}",
        *(
            ["--true-steering-ratio", repr(cfg.true_steering_ratio)]
            if cfg.true_steering_ratio
            else []
        ),
        "--true-steering-offset-deg",
        repr(cfg.true_steering_offset_deg),
        "--speed-scale-error",
        repr(cfg.speed_scale_error),
        "--gps-noise-scale",
        repr(cfg.gps_noise_scale),
        "--sensor-noise-scale",
        repr(cfg.sensor_noise_scale),
        "--interface",
        cfg.interface,
        "--attack",
        a.kind,
    ]
    if a.kind != "none":
        cmd += ["--attack-start", repr(a.start_s)]
        if a.duration_s is not None:
            cmd += ["--attack-duration", repr(a.duration_s)]
        param = {
            "jump": ("--jump-m", a.jump_m),
            "drift": ("--drift-mps", a.drift_mps),
            "delay": ("--delay-s", a.delay_s),
            "push": ("--delay-s", a.delay_s),
            "dropout": ("--dropout-s", a.dropout_s),
        }.get(a.kind)
        if param:
            cmd += [param[0], repr(param[1])]
    return cmd


def write_drive(
    drive_: Drive, prefix: str | Path, *, command: Sequence[str], profile_path: str
) -> tuple[Path, Path, Path]:
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    log, nmea, meta = (prefix.with_name(prefix.name + ext) for ext in (".log", ".nmea", ".json"))
    log.write_text("\n".join(drive_.can_lines()) + "\n")
    nmea.write_text("\n".join(drive_.gps.lines) + "\n")
    meta.write_text(
        json.dumps(
            drive_.metadata(command=command, profile_path=profile_path), separators=(",", ":")
        )
        + "\n"
    )
    return log, nmea, meta
