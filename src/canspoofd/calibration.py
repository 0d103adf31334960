"""Calibration from a drive where GPS is trusted: steering ratio, offset, speed scale, Method II.

1. GPS gives the path curvature: kappa = yaw rate / speed, the yaw rate from
   the heading of the fix-to-fix track over a ~2 s span.
2. Method I predicts kappa = tan((delta - delta0) / r) / l ~ (delta - delta0) / (r l),
   so a robust straight-line fit of kappa l against the wheel angle delta gives
   r and the offset delta0 (least squares, 3-sigma outliers dropped twice).
3. Like the paper, r is then swept over 11..20 (and around the LS value) to
   minimise the mean reconstruction error of a replay of the drive; the
   offset is swept around its LS value the same way, and both are refined.
   The GPS-derived heading rate is noisy and lags, so the LS offset is only a
   starting point (on the Ford trace it was 4 degrees off).
4. Method II fits kappa(delta - delta0) as a cubic by least squares.

Only points where the model holds are used: speed over 3 m/s and a wheel
angle under 270 degrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from canspoofd.engine import Engine
from canspoofd.errors import CalibrationError
from canspoofd.geo import LocalFrame
from canspoofd.profile import VehicleProfile
from canspoofd.regression import DEGREE
from canspoofd.replay import Drive, replay_drive
from canspoofd.samples import SpeedSample

MIN_SPEED_MPS = 3.0
MAX_WHEEL_RAD = math.radians(270.0)
SPAN_S = 2.0
MIN_MOVING_S = 60.0
# A turn: radius under 200 m. Less than this much turning cannot pin the ratio down.
TURN_CURVATURE_PER_M = 1.0 / 200.0
MIN_TURNING_S = 10.0
PAPER_RATIO_RANGE = (11.0, 20.0)


@dataclass(frozen=True, slots=True)
class ErrorFigures:
    mean_m: float
    max_m: float
    fixes: int


@dataclass(frozen=True, slots=True)
class CalibrationResult:
    steering_ratio: float
    steering_ratio_least_squares: float
    steering_offset_deg: float
    steering_offset_least_squares_deg: float
    speed_scale: float
    regression_coeffs: tuple[float, ...]
    curvature_rms_per_m: float
    points: int
    turning_s: float
    before_kinematic: ErrorFigures
    after_kinematic: ErrorFigures
    after_regression: ErrorFigures
    sweep: tuple[tuple[tuple[float, float], float], ...]  # ((ratio, offset deg), mean error m)

    def apply(self, profile: VehicleProfile) -> VehicleProfile:
        return replace(profile.with_calibration(steering_ratio=round(self.steering_ratio, 3),
                                                steering_offset_deg=round(self.steering_offset_deg, 3),
                                                regression_coeffs=self.regression_coeffs),
                       speed_scale=round(self.speed_scale, 4))


@dataclass(frozen=True, slots=True)
class CurvaturePoints:
    time: np.ndarray
    speed_mps: np.ndarray
    wheel_rad: np.ndarray
    curvature_per_m: np.ndarray
    gps_speed_mps: np.ndarray


def curvature_points(drive: Drive) -> CurvaturePoints:
    """GPS-derived curvature at each fix, with the CAN speed and wheel angle averaged over the same span."""
    if len(drive.fixes) < 10:
        raise CalibrationError(f"the drive has {len(drive.fixes)} GPS fixes; calibration needs a drive "
                               "of a few minutes with GPS")
    speeds = [s for s in drive.samples if isinstance(s, SpeedSample)]
    wheels = [s for s in drive.samples if not isinstance(s, SpeedSample)]
    if len(speeds) < 10 or len(wheels) < 10:
        raise CalibrationError("the CAN log has no speed or no steering samples for this profile: "
                               "check [can.speed] and [can.steering]")
    frame = LocalFrame(drive.fixes[0].lat_deg, drive.fixes[0].lon_deg)
    t = np.array([f.time for f in drive.fixes])
    xy = np.array([frame.to_xy(f.lat_deg, f.lon_deg) for f in drive.fixes])
    rate_hz = (len(t) - 1) / max(t[-1] - t[0], 1e-9)
    k = max(1, int(round(SPAN_S * rate_hz / 2)))
    # Heading of the chord through each fix, then its rate over the same half-span.
    d = xy[2 * k:] - xy[:-2 * k]
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    chord_speed = np.hypot(d[:, 0], d[:, 1]) / (t[2 * k:] - t[:-2 * k])
    tc = t[k:-k]
    rate = (heading[2 * k:] - heading[:-2 * k]) / (tc[2 * k:] - tc[:-2 * k])
    tm = tc[k:-k]
    gps_speed = chord_speed[k:-k]

    st, sv = np.array([s.time for s in speeds]), np.array([s.speed_mps for s in speeds])
    wt, wv = np.array([s.time for s in wheels]), np.array([s.steering_wheel_rad for s in wheels])
    speed = _window_mean(st, sv, tm, SPAN_S)
    wheel = _window_mean(wt, wv, tm, SPAN_S)
    with np.errstate(invalid="ignore", divide="ignore"):
        curvature = rate / speed
    ok = np.isfinite(curvature) & np.isfinite(wheel) & (speed > MIN_SPEED_MPS) & (np.abs(wheel) < MAX_WHEEL_RAD)
    return CurvaturePoints(tm[ok], speed[ok], wheel[ok], curvature[ok], gps_speed[ok])


def _window_mean(t: np.ndarray, v: np.ndarray, at: np.ndarray, span_s: float) -> np.ndarray:
    csum = np.concatenate([[0.0], np.cumsum(v)])
    lo = np.searchsorted(t, at - span_s, side="left")
    hi = np.searchsorted(t, at + span_s, side="right")
    n = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[hi] - csum[lo]) / np.maximum(n, 1), np.nan)


def _robust_polyfit(x: np.ndarray, y: np.ndarray, degree: int) -> tuple[np.ndarray, float]:
    keep = np.ones(len(x), dtype=bool)
    for _ in range(3):
        coeffs = np.polyfit(x[keep], y[keep], degree)
        resid = y - np.polyval(coeffs, x)
        sigma = float(np.std(resid[keep]))
        keep = np.abs(resid) <= 3.0 * sigma + 1e-12
    return coeffs, float(np.sqrt(np.mean(resid[keep] ** 2)))


def reconstruction_error(profile: VehicleProfile, drive: Drive, method: str = "kinematic") -> ErrorFigures:
    """Mean and max distance between each fix and the re-anchored reconstruction, nothing latched."""
    engine = Engine(profile=profile, method=method, threshold_m=math.inf)
    replay_drive(engine, drive)
    stats = engine.errors
    if stats.n == 0:
        return ErrorFigures(math.nan, math.nan, 0)
    return ErrorFigures(stats.total_m / stats.n, stats.max_m, stats.n)


def calibrate(profile: VehicleProfile, drive: Drive, *,
              ratio_range: tuple[float, float] = PAPER_RATIO_RANGE) -> CalibrationResult:
    points = curvature_points(drive)
    dt = np.diff(points.time, prepend=points.time[0])
    moving_s = float(np.sum(np.minimum(dt, 1.0)))
    if moving_s < MIN_MOVING_S:
        raise CalibrationError(f"drive too short: {moving_s:.0f} s above {MIN_SPEED_MPS:.0f} m/s with GPS; "
                               f"calibration needs at least {MIN_MOVING_S:.0f} s")
    turning = np.abs(points.curvature_per_m) > TURN_CURVATURE_PER_M
    turning_s = float(np.sum(np.minimum(dt, 1.0)[turning]))
    if turning_s < MIN_TURNING_S:
        raise CalibrationError(f"drive too straight: {turning_s:.0f} s of turning tighter than a 200 m radius; "
                               f"calibration needs at least {MIN_TURNING_S:.0f} s (drive a few junctions or a "
                               "roundabout)")

    (slope, intercept), _ = _robust_polyfit(points.wheel_rad, points.curvature_per_m * profile.wheelbase_m, 1)
    if slope <= 0:
        flip = "right" if profile.steering.positive == "left" else "left"
        raise CalibrationError("the steering sign looks inverted (the car turns against the wheel): set "
                               f'positive = "{flip}" under [can.steering] and calibrate again')
    ratio_ls = 1.0 / slope
    offset_rad = -intercept / slope
    offset_deg = math.degrees(offset_rad)

    moving = points.speed_mps > 5.0
    scale = float(np.median(points.gps_speed_mps[moving] / points.speed_mps[moving])) if moving.any() else 1.0
    scale = scale * profile.speed_scale
    if not 0.8 < scale < 1.25:
        raise CalibrationError(f"GPS and CAN speed disagree by a factor {scale:.2f}: check [can.speed] unit")

    sweep: dict[tuple[float, float], float] = {}

    def error_at(r: float, offset: float) -> float:
        key = (round(r, 3), round(offset, 3))
        if key not in sweep:
            trial = replace(profile, steering_ratio=key[0], steering_offset_deg=key[1], speed_scale=scale)
            sweep[key] = reconstruction_error(trial, drive).mean_m
        return sweep[key]

    # The paper's sweep over r, then the offset around the LS value, then both refined.
    lo, hi = min(ratio_range[0], ratio_ls * 0.9), max(ratio_range[1], ratio_ls * 1.1)
    def best_of(values: np.ndarray, error: Callable[[float], float]) -> float:
        return float(min((float(v) for v in values), key=error))

    ratio = best_of(np.arange(lo, hi + 1e-9, 0.5), lambda r: error_at(r, offset_deg))
    offset_deg = best_of(np.arange(offset_deg - 5.0, offset_deg + 5.0 + 1e-9, 0.5), lambda o: error_at(ratio, o))
    for _ in range(2):
        ratio = best_of(np.arange(ratio - 0.5, ratio + 0.5 + 1e-9, 0.05), lambda r: error_at(r, offset_deg))
        offset_deg = best_of(np.arange(offset_deg - 0.5, offset_deg + 0.5 + 1e-9, 0.1), lambda o: error_at(ratio, o))
    best, offset_deg = round(ratio, 3), round(offset_deg, 3)
    offset_rad = math.radians(offset_deg)
    coeffs, rms = _robust_polyfit(points.wheel_rad - offset_rad, points.curvature_per_m, DEGREE)
    regression = tuple(float(c) for c in coeffs[::-1])  # lowest power first
    fitted = replace(profile, steering_ratio=best, steering_offset_deg=offset_deg, speed_scale=scale,
                     regression_coeffs=regression)
    return CalibrationResult(
        steering_ratio=best, steering_ratio_least_squares=ratio_ls, steering_offset_deg=offset_deg,
        steering_offset_least_squares_deg=math.degrees(-intercept / slope),
        speed_scale=scale, regression_coeffs=regression, curvature_rms_per_m=rms, points=len(points.time),
        turning_s=turning_s,
        before_kinematic=reconstruction_error(profile, drive),
        after_kinematic=reconstruction_error(fitted, drive),
        after_regression=reconstruction_error(fitted, drive, "regression"),
        sweep=tuple(sorted(sweep.items())),
    )
