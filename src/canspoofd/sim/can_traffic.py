"""The bus of a synthetic drive: the profile's speed and steering frames, and traffic to ignore.

Speed and steering are the truth plus sensor noise, encoded through the
profile's DBC messages (so they carry its quantisation) at their periods,
with a random phase and arbitration jitter on every receive time. Beside
them run the DBC's other messages and two IDs it does not know, which the
detector must ignore.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cantools.database
import numpy as np

from canspoofd.core.decode import encode_speed_and_steering
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.candump import CanFrame
from canspoofd.sim.driver import STEP_S, Truth

# Wheel-speed and steering-angle sensor noise, before DBC quantisation.
SPEED_NOISE_SIGMA_KPH = 0.03
STEERING_NOISE_SIGMA_DEG = 0.05
# Wheel-speed sensors lose the tooth signal at a crawl; below this CAN says 0.
SPEED_SENSOR_MIN_MPS = 0.05
# Arbitration and driver latency on the receive timestamps.
CAN_JITTER_SIGMA_S = 150e-6
CAN_JITTER_MAX_S = 500e-6
SPEED_PERIOD_S = 0.02
STEERING_PERIOD_S = 0.01
# Traffic the detector must ignore: (frame id, period s) not in the demo DBC, (DBC name, period s).
_UNKNOWN_IDS = ((0x2F8, 0.05), (0x6A1, 1.0))  # wheel speeds, a slow status
_DBC_TRAFFIC = (("ENGINE_DATA", 0.02), ("BRAKE_STATUS", 0.04), ("BODY_STATUS", 0.2))


def stamps(rng: np.random.Generator, duration_s: float, period_s: float) -> np.ndarray:
    """Periodic receive times in [0, duration_s) with a random phase and arbitration jitter."""
    nominal = rng.uniform(0.0, period_s) + np.arange(0.0, duration_s, period_s)
    nominal = nominal[nominal < duration_s]
    jitter = np.clip(
        rng.normal(0.0, CAN_JITTER_SIGMA_S, nominal.shape), -CAN_JITTER_MAX_S, CAN_JITTER_MAX_S
    )
    times: np.ndarray = np.clip(nominal + jitter, 0.0, duration_s - 1e-6)
    return times


def engine_rpm(speed_mps: np.ndarray) -> np.ndarray:
    """A six-speed automatic: overall ratios over a 0.32 m tyre, shifting by speed."""
    overall = np.array([14.0, 8.6, 5.6, 4.2, 3.2, 2.6])
    upshift = np.array([4.5, 8.5, 13.0, 17.5, 23.0])
    gear = np.searchsorted(upshift, speed_mps)
    rpm = speed_mps / 0.32 * overall[gear] * 60.0 / (2.0 * math.pi)
    at_least_idle: np.ndarray = np.maximum(rpm, 720.0)
    return at_least_idle


def can_frames(
    truth: Truth,
    profile: VehicleProfile,
    db: cantools.database.Database,
    rng: np.random.Generator,
    *,
    duration_s: float,
    start_us: int,
    speed_scale_error: float = 0.0,
    sensor_noise_scale: float = 1.0,
) -> list[CanFrame]:
    """Every frame of the drive, time-sorted: speed and steering through the profile, plus traffic.

    CAN speed is the true speed times ``1 + speed_scale_error``; ``sensor_noise_scale``
    multiplies the sensor noise (the DBC's quantisation stays).
    """
    noise = sensor_noise_scale
    frames: list[CanFrame] = []

    def add(times: np.ndarray, frame_id: int, payloads: Sequence[bytes]) -> None:
        for t, data in zip(times, payloads, strict=True):
            frames.append(CanFrame(start_us + round(float(t) * 1e6), frame_id, data))

    speed_msg = db.get_message_by_name(profile.speed.message)
    steer_msg = db.get_message_by_name(profile.steering.message)
    speed_names = {s.name for s in speed_msg.signals}
    steer_names = {s.name for s in steer_msg.signals}

    times = stamps(rng, duration_s, SPEED_PERIOD_S)
    speed = truth.at(times, "speed_mps") * (1.0 + speed_scale_error)
    moving = speed >= SPEED_SENSOR_MIN_MPS
    speed = np.where(
        moving,
        np.maximum(speed + rng.normal(0.0, SPEED_NOISE_SIGMA_KPH / 3.6 * noise, times.shape), 0.0),
        0.0,
    )
    payloads = []
    for i, v in enumerate(speed):
        extra: dict[str, float] = {
            k: val for k, val in (("COUNTER", i % 16), ("SPEED_VALID", 1)) if k in speed_names
        }
        payloads.append(encode_speed_and_steering(db, profile, speed_mps=float(v), extra=extra)[1])
    add(times, speed_msg.frame_id, payloads)

    times = stamps(rng, duration_s, STEERING_PERIOD_S)
    wheel = truth.at(times, "steering_wheel_rad") + rng.normal(
        0.0, math.radians(STEERING_NOISE_SIGMA_DEG) * noise, times.shape
    )
    rate_dps = np.degrees(
        np.interp(times, truth.time_s, np.gradient(truth.steering_wheel_rad, STEP_S))
    )
    # STEER_RATE is in the wheel's own sign convention, like STEER_ANGLE.
    rate_sign = 1.0 if profile.steering.positive == "left" else -1.0
    payloads = []
    for i, (a, rate) in enumerate(zip(wheel, rate_dps, strict=True)):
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
        times = stamps(rng, duration_s, period)
        v = truth.at(times, "speed_mps")
        a = np.interp(times, truth.time_s, accel)
        fields: list[dict[str, Any]]
        if name == "ENGINE_DATA":
            rpm = engine_rpm(v) + rng.normal(0.0, 8.0, times.shape)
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
                for x, y, z in zip(rpm, throttle, coolant, strict=True)
            ]
        elif name == "BRAKE_STATUS":
            braking = (a < -0.4) | (v < 0.05)
            pressure = np.where(v < 0.05, 12.0, np.maximum(-a, 0.0) * 11.0) * braking
            fields = [
                {"BRAKE_PRESSED": int(b), "BRAKE_PRESSURE": float(p)}
                for b, p in zip(braking, pressure, strict=True)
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
        times = stamps(rng, duration_s, period)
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
