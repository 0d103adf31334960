"""The GPS receiver of a synthetic drive: epochs, receiver noise and the NMEA it prints.

Noise of a typical single-frequency automotive receiver, open sky: a slowly
wandering bias per axis (multipath, ionosphere, ephemeris), first-order
Gauss-Markov,

    b_k = exp(-dt / tau) b_{k-1} + sigma sqrt(1 - exp(-2 dt / tau)) w_k,

plus a white part, and a Doppler velocity much better than the position.
Satellites and HDOP wander slowly. The noise is added to what the receiver
computes (``sim.attacks.ReportedEpochs``): a spoofer moves the solution,
not the receiver's own errors.

Receivers differ in what they print: some compute a new solution less often
than they print (``update_hz``: a 10 Hz output of a 1 Hz engine repeats each
position for nine epochs, the time advancing), some report position only
(RMC speed and course empty).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from canspoofd.core.nmea import format_fix, format_no_fix
from canspoofd.model.geo import LocalFrame, heading_to_course_deg
from canspoofd.sim.attacks import ReportedEpochs

GPS_BIAS_SIGMA_M = 1.2
GPS_BIAS_TAU_S = 45.0
GPS_WHITE_SIGMA_M = 0.4
GPS_VELOCITY_SIGMA_MPS = 0.08


@dataclass(frozen=True)
class GpsTrack:
    """The receiver's epochs: what it reports (attack applied, before noise) and what it prints."""

    time_s: np.ndarray  # relative to the drive start
    x_m: np.ndarray  # reported, noise-free (NaN while without fix)
    y_m: np.ndarray
    valid: np.ndarray
    lines: tuple[str, ...]


def epochs(start_time: float, duration_s: float, rate_hz: float) -> np.ndarray:
    """Epoch times on the UTC centisecond grid NMEA can express, relative to ``start_time``."""
    start_cs = math.ceil(round(start_time * 100.0, 6))
    offset_s = start_cs / 100.0 - start_time
    k = np.arange(0, int(duration_s * rate_hz) + 2)
    cs = start_cs + np.round(k * 100.0 / rate_hz).astype(np.int64)
    rel = (cs - start_cs) / 100.0 + offset_s
    inside: np.ndarray = rel[rel < duration_s]
    return inside


def solution_epochs(time_s: np.ndarray, update_hz: float | None) -> np.ndarray:
    """For each epoch, the epoch whose solution it prints: the first of its update period

        slot_i = floor((t_i - t_0) update_hz),

    every epoch its own when ``update_hz`` is None.
    """
    index = np.arange(len(time_s))
    if update_hz is None or not len(time_s):
        return index
    # The epochs sit on a centisecond grid: a slot boundary computed a hair under is still one.
    slot = np.floor((time_s - time_s[0]) * update_hz + 1e-6).astype(np.int64)
    first = np.r_[True, slot[1:] != slot[:-1]]
    held: np.ndarray = np.maximum.accumulate(np.where(first, index, 0))
    return held


def receive(
    reported: ReportedEpochs,
    frame: LocalFrame,
    rng: np.random.Generator,
    *,
    start_time: float,
    rate_hz: float,
    noise_scale: float = 1.0,
    update_hz: float | None = None,
    position_only: bool = False,
    logged: np.ndarray | None = None,
) -> GpsTrack:
    """The receiver's noise on the reported track, printed as RMC + GGA (no-fix while invalid).

    ``update_hz``: how often it computes a new solution (``solution_epochs``); ``position_only``
    leaves speed and course empty; epochs where ``logged`` is False are not printed (the logger
    recorded nothing then).
    """
    t, x, y = reported.time_s, reported.x_m, reported.y_m
    ve, vn, valid, frozen = reported.east_mps, reported.north_mps, reported.valid, reported.frozen
    gn = noise_scale
    n = len(t)
    source = solution_epochs(t, update_hz)
    dt_s = np.diff(t, prepend=t[0] - 1.0 / rate_hz)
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
    # The latest solution printed, and its epoch: what an epoch between updates repeats.
    solution: tuple[float, float, float, float] | None = None  # lat, lon, speed, course
    solution_epoch = -1
    for i in range(n):
        utc = round(start_time + float(t[i]), 2)
        # Sky geometry changes slowly: a satellite rises or sets every half minute or so.
        if sat_draw[i] < dt_s[i] / 30.0:
            satellites = min(max(satellites + int(sat_step[i]), 8), 12)
        hdop = min(max(hdop + 0.02 * hdop_noise[i] - 0.01 * (hdop - 0.95), 0.8), 1.2)
        hdop_shown = min(max(hdop + 0.15 * (10 - satellites) / 2.0, 0.8), 1.2)
        printed = logged is None or bool(logged[i])
        if not valid[i]:
            if printed:
                lines.extend(format_no_fix(utc))
            continue
        if frozen[i] and last_fix is not None:
            lat, lon, course = last_fix
            speed = 0.0
        elif source[i] != i and solution is not None and solution_epoch == source[i]:
            lat, lon, speed, course = solution
        else:
            ex = x[i] + gn * (bias[i, 0] + white[i, 0])
            ny = y[i] + gn * (bias[i, 1] + white[i, 1])
            lat, lon = frame.to_latlon(float(ex), float(ny))
            vx, vy = ve[i] + gn * vel_noise[i, 0], vn[i] + gn * vel_noise[i, 1]
            speed = math.hypot(vx, vy)
            course = heading_to_course_deg(math.atan2(vy, vx))
            last_fix = (lat, lon, course)
            solution, solution_epoch = (lat, lon, speed, course), i
        if not printed:
            continue
        lines.extend(
            format_fix(
                utc,
                lat,
                lon,
                speed_mps=None if position_only else speed,
                course_deg=None if position_only else course,
                satellites=satellites,
                hdop=hdop_shown,
            )
        )
    held = (source != np.arange(n)) & valid[source]
    x_out = np.where(valid, np.where(held, x[source], x), np.nan)
    y_out = np.where(valid, np.where(held, y[source], y), np.nan)
    if frozen.any():
        first = int(np.argmax(frozen))
        if first > 0:
            x_out = np.where(frozen, x_out[first - 1], x_out)
            y_out = np.where(frozen, y_out[first - 1], y_out)
    return GpsTrack(t, x_out, y_out, valid, tuple(lines))
