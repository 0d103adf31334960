"""Calibration from a drive where GPS is trusted: steering ratio, offset, speed scale, Method II.

1. The GPS track gives the heading change over short spans (3 s; the
   headings of ~1 s chords at the span's ends). CAN gives, over the same span, the moments
   M_k = integral of v (delta - delta0)^k dt (speed and wheel held between samples).
2. Both methods are linear in their unknowns on these spans, so no derivative
   of noisy GPS is taken and CAN is not smoothed:
       Method I,  small angles:  d(theta) = (M_1 - delta0 M_0) / (r l)
       Method II:               d(theta) = sum_k c_k M_k
   Least squares (3-sigma outliers dropped twice) gives delta0 and c_k over every span, and r
   over the turning spans alone, delta0 held: on straights the wheel's resolution is noise in
   the regressor, which biases a fit over them towards a higher ratio (errors in variables).
3. Like the paper, r is then swept over 11..20 (and around the LS value) to
   minimise the mean reconstruction error of a replay of the drive; the
   offset is swept around its LS value the same way, and both are refined.
   The sweep's r is written where it agrees with least squares' within the
   calibrated prior; else least squares' where it alone is that precise (the
   sweep's error is mostly the straights', which hardly see r); else the
   profile's stays.
4. The speed scale is the median of GPS over CAN distance on straight spans.
5. On the calibrated car, the noise figures the consistency gates rest on are
   estimated by maximum likelihood (canspoofd.learn.noise_estimation).

A drive with too little turning for the ratio (a motorway), or too short for
the sweep, still has straight spans: from them the speed scale (4.), and the
steering offset with the profile's ratio r0 held, by least squares on

    d(theta) - s M_1 / (r0 l) = -(s / (r0 l)) delta0 M_0

The ratio, and Method II, stay the profile's. A figure is listed in the
profile's ``calibrated`` only if it was measured at least as precisely as the
calibrated prior the estimator then gives it (EstimatorConfig.offset_sigma_deg,
gain_sigma, speed_scale_sigma); for the ratio, the turns' least-squares error
and, where the sweep's ratio is written, its disagreement with it. The noise
figures are estimated under the priors the written profile claims.

Only spans where the model holds are used: speed over 3 m/s, and a wheel
angle within two turns of centre.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from canspoofd.core.engine import Engine, Method

# One span definition for offline and online calibration; a turn is a radius under 200 m.
from canspoofd.core.online_calibration import (
    CHORD_HALF_S,
    MIN_STRAIGHT_S,
    MIN_TURNING_S,
    SPAN_S,
    STRAIGHT_SPAN_RAD,
    TURN_CURVATURE_PER_M,
)
from canspoofd.core.online_calibration import MIN_HEADING_SPEED_MPS as MIN_SPEED_MPS
from canspoofd.core.paper.regression import DEGREE
from canspoofd.errors import CalibrationError
from canspoofd.learn.noise_estimation import (
    SEARCH_CAN_PERIOD_S,
    NoiseEstimate,
    estimate_noise,
    held_at,
)
from canspoofd.model.geo import LocalFrame
from canspoofd.model.profile import CALIBRATED_FIGURES, CalibratedFigure, VehicleProfile
from canspoofd.model.samples import SpeedSample
from canspoofd.offline.replay import Drive, replay_drive

# Past full lock (about 1.5 turns on most cars) a reading is bogus. No tighter cap: the Method II
# polynomial must be fitted over every wheel angle it will be used at, a cubic extrapolates badly.
MAX_WHEEL_RAD = math.radians(720.0)
MIN_MOVING_S = 60.0
PAPER_RATIO_RANGE = (11.0, 20.0)
# The sweep's resolution: the paper's finest grid steps.
RATIO_RESOLUTION = 0.05
OFFSET_RESOLUTION_DEG = 0.1
INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0
# Standard error of a median over that of a mean, for normal errors (sqrt(pi / 2)); and the
# standard deviation over the median absolute deviation.
MEDIAN_EFFICIENCY = math.sqrt(math.pi / 2.0)
MAD_TO_SIGMA = 1.4826
# Where the written ratio came from (``_calibrate_fully``).
RatioSource = Literal["sweep", "least_squares", "profile"]


@dataclass(frozen=True, slots=True)
class ErrorFigures:
    mean_m: float
    max_m: float
    fixes: int


@dataclass(frozen=True, slots=True)
class CalibrationResult:
    """What a drive measured. ``measured``: the figures it calibrated; ``kept``: those it left
    as the profile had them; ``partial_reason``: why the steering ratio was not measured (""
    when it was)."""

    steering_ratio: float
    steering_ratio_least_squares: float | None  # None: the ratio was not measured
    steering_offset_deg: float
    steering_offset_least_squares_deg: float
    speed_scale: float
    regression_coeffs: tuple[float, ...]
    heading_rms_deg: float  # Method II's residual on the spans, or the offset fit's
    spans: int
    turning_s: float
    before_kinematic: ErrorFigures
    after_kinematic: ErrorFigures
    after_regression: ErrorFigures | None  # None: Method II was not fitted
    sweep: tuple[tuple[tuple[float, float], float], ...]  # ((ratio, offset deg), mean error m)
    noise: NoiseEstimate | None
    measured: frozenset[CalibratedFigure] = frozenset(CALIBRATED_FIGURES)
    kept: frozenset[CalibratedFigure] = frozenset()
    straight_s: float = 0.0
    speed_scale_sigma: float = math.nan  # standard error of the median
    steering_ratio_sigma: float = math.nan  # relative; nan where there were no turns
    steering_ratio_swept: float | None = None  # the sweep's; None where there were no turns
    steering_ratio_source: RatioSource = "profile"
    steering_offset_sigma_deg: float = math.nan  # of the held-ratio fit; nan after the sweep
    partial_reason: str = ""

    def calibrated(self, profile: VehicleProfile) -> frozenset[CalibratedFigure]:
        """What the profile this result is applied to may claim: the figures measured, and
        those the profile had calibrated and this drive kept."""
        return self.measured | (profile.calibrated & self.kept)

    def apply(self, profile: VehicleProfile) -> VehicleProfile:
        car = replace(
            profile.with_calibration(
                steering_ratio=round(self.steering_ratio, 3),
                steering_offset_deg=round(self.steering_offset_deg, 3),
                regression_coeffs=self.regression_coeffs,
            ),
            speed_scale=round(self.speed_scale, 4),
            calibrated=self.calibrated(profile),
        )
        return car if self.noise is None else self.noise.apply(car)


class Spans:
    """GPS heading change and CAN moments over short spans between fixes."""

    def __init__(self, drive: Drive, *, span_s: float = SPAN_S) -> None:
        if len(drive.fixes) < 10:
            raise CalibrationError(
                f"the drive has {len(drive.fixes)} GPS fixes; calibration needs a drive "
                "of a few minutes with GPS"
            )
        speeds = [s for s in drive.samples if isinstance(s, SpeedSample)]
        wheels = [s for s in drive.samples if not isinstance(s, SpeedSample)]
        if len(speeds) < 10 or len(wheels) < 10:
            raise CalibrationError(
                "the CAN log has no speed or no steering samples for this profile: "
                "check [can.speed] and [can.steering]"
            )
        # The zero-order-hold grid of both signals, as the integrator sees them.
        st, sv = np.array([s.time for s in speeds]), np.array([s.speed_mps for s in speeds])
        wt, wv = (
            np.array([s.time for s in wheels]),
            np.array([s.steering_wheel_rad for s in wheels]),
        )
        grid = np.union1d(st, wt)
        self._t = grid
        self._v = sv[np.clip(np.searchsorted(st, grid, side="right") - 1, 0, None)]
        self._d = wv[np.clip(np.searchsorted(wt, grid, side="right") - 1, 0, None)]
        self._dt = np.diff(grid, append=grid[-1])

        frame = LocalFrame(drive.fixes[0].lat_deg, drive.fixes[0].lon_deg)
        t = np.array([f.time for f in drive.fixes])
        xy = np.array([frame.to_xy(f.lat_deg, f.lon_deg) for f in drive.fixes])
        rate_hz = float((len(t) - 1) / max(t[-1] - t[0], 1e-9))
        # Chords about a second long: shorter ones turn receiver noise into degrees of heading.
        h = max(1, round(CHORD_HALF_S * rate_hz))
        chord = xy[2 * h :] - xy[: -2 * h]
        heading = np.unwrap(np.arctan2(chord[:, 1], chord[:, 0]))
        chord_ok = np.hypot(chord[:, 0], chord[:, 1]) > 2.0
        tc, xc = t[h:-h], xy[h:-h]
        m = max(1, round(span_s * rate_hz))
        a, b = np.arange(len(tc) - m), np.arange(m, len(tc))
        self.start, self.end = tc[a], tc[b]
        self.heading_change_rad = heading[b] - heading[a]
        self.gps_distance_m = np.hypot(*(xc[b] - xc[a]).T)
        self.can_distance_m = self.moment(0)
        duration = self.end - self.start
        lo = np.searchsorted(grid, self.start)
        hi = np.searchsorted(grid, self.end, side="right")
        wheel_peak = np.array(
            [np.max(np.abs(self._d[i:j])) if j > i else np.inf for i, j in zip(lo, hi, strict=True)]
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            self.valid = (
                chord_ok[a]
                & chord_ok[b]
                & (self.can_distance_m > MIN_SPEED_MPS * duration)
                & (wheel_peak < MAX_WHEEL_RAD)
                & (duration < 3 * span_s)
            )
        self.fix_period_s = 1.0 / rate_hz

    def moment(self, k: int, offset_rad: float = 0.0) -> np.ndarray:
        """Per span: the integral of v (delta - offset)^k dt."""
        cumulative = np.concatenate(
            [[0.0], np.cumsum(self._v * (self._d - offset_rad) ** k * self._dt)]
        )[:-1]
        span: np.ndarray = np.interp(self.end, self._t, cumulative) - np.interp(
            self.start, self._t, cumulative
        )
        return span


def _standard_errors(features: np.ndarray, rms: float, fix_period_s: float) -> np.ndarray:
    """The least-squares coefficients' standard errors, rms sqrt(diag((X'X)^-1)), with one
    span's worth of overlapping spans counted as one (they share their fixes)."""
    overlap = max(SPAN_S / fix_period_s, 1.0)
    inverse = np.linalg.inv(features.T @ features)
    errors: np.ndarray = rms * np.sqrt(overlap * np.diag(inverse))
    return errors


def _robust_lstsq(features: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    keep = np.ones(len(target), dtype=bool)
    for _ in range(3):
        coeffs = np.linalg.lstsq(features[keep], target[keep], rcond=None)[0]
        resid = target - features @ coeffs
        sigma = float(np.std(resid[keep]))
        keep = np.abs(resid) <= 3.0 * sigma + 1e-12
    return coeffs, float(np.sqrt(np.mean(resid[keep] ** 2)))


def golden_minimum(error: Callable[[float], float], lo: float, hi: float, tol: float) -> float:
    """The minimum of an error unimodal on [lo, hi], to within ``tol``: golden-section search,
    each evaluation keeping 1 / phi = 0.618 of the bracket (Kiefer 1953)."""
    a, b = lo, hi
    c, d = b - INV_PHI * (b - a), a + INV_PHI * (b - a)
    fc, fd = error(c), error(d)
    while b - a > tol:
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - INV_PHI * (b - a)
            fc = error(c)
        else:
            a, c, fc = c, d, fd
            d = a + INV_PHI * (b - a)
            fd = error(d)
    return c if fc <= fd else d


def reconstruction_error(
    profile: VehicleProfile, drive: Drive, method: Method = "kinematic"
) -> ErrorFigures:
    """Mean and max distance between each fix and the re-anchored reconstruction, never latched."""
    engine = Engine(profile=profile, method=method, threshold_m=math.inf)
    replay_drive(engine, drive)
    stats = engine.errors
    if stats.n == 0:
        return ErrorFigures(math.nan, math.nan, 0)
    return ErrorFigures(stats.total_m / stats.n, stats.max_m, stats.n)


@dataclass(frozen=True, slots=True)
class _SpeedScale:
    value: float
    sigma: float  # standard error
    straight_s: float


def _speed_scale(spans: Spans, ok: np.ndarray, profile: VehicleProfile) -> _SpeedScale:
    """The median of GPS over CAN distance on straight spans, times the profile's scale.

    Standard error: sqrt(pi/2) 1.4826 MAD / sqrt(n), n the straight time over the span length
    (spans overlap: one span's worth of them shares its fixes)."""
    straight = (
        ok & (np.abs(spans.heading_change_rad) < STRAIGHT_SPAN_RAD) & (spans.can_distance_m > 10.0)
    )
    straight_s = float(np.sum(straight)) * spans.fix_period_s
    if not straight.any():
        return _SpeedScale(profile.speed_scale, math.inf, 0.0)
    ratios = spans.gps_distance_m[straight] / spans.can_distance_m[straight]
    median = float(np.median(ratios))
    spread = MAD_TO_SIGMA * float(np.median(np.abs(ratios - median)))
    independent = max(straight_s / SPAN_S, 1.0)
    sigma = MEDIAN_EFFICIENCY * spread / math.sqrt(independent) * profile.speed_scale
    return _SpeedScale(median * profile.speed_scale, sigma, straight_s)


def _refusal(moving_s: float, turning_s: float, straight_s: float) -> CalibrationError:
    straight = (
        f"{straight_s:.0f} s straight (the speed scale and the steering offset need "
        f"{MIN_STRAIGHT_S:.0f} s)"
    )
    if moving_s < MIN_MOVING_S:
        return CalibrationError(
            f"drive too short: {moving_s:.0f} s above {MIN_SPEED_MPS:.0f} m/s with GPS, "
            f"{straight}; calibration needs at least {MIN_MOVING_S:.0f} s"
        )
    return CalibrationError(
        f"drive too straight: {turning_s:.0f} s of turning tighter than a 200 m radius, "
        f"{straight}; calibration needs at least {MIN_TURNING_S:.0f} s of turning (drive a few "
        "junctions or a roundabout)"
    )


def calibrate(
    profile: VehicleProfile,
    drive: Drive,
    *,
    ratio_range: tuple[float, float] = PAPER_RATIO_RANGE,
    noise: bool = True,
    progress: Callable[[int], None] = lambda evaluations: None,
    method: Method = "kinematic",
) -> CalibrationResult:
    """Fit every figure on a drive with turns; on one without (too short or too straight for
    the ratio), the speed scale and the offset only (see the module's docstring). ``method``:
    the reconstruction the noise figures are estimated with."""
    spans = Spans(drive)
    ok = spans.valid
    moving_s = float(np.sum(ok)) * spans.fix_period_s
    with np.errstate(invalid="ignore", divide="ignore"):
        curvature = np.abs(spans.heading_change_rad) / spans.can_distance_m
    turning = ok & (curvature > TURN_CURVATURE_PER_M)
    turning_s = float(np.sum(turning)) * spans.fix_period_s
    scale = _speed_scale(spans, ok, profile)
    if not 0.8 < scale.value < 1.25:
        raise CalibrationError(
            f"GPS and CAN speed disagree by a factor {scale.value:.2f}: check [can.speed] unit"
        )
    scale_measured = (
        scale.straight_s >= MIN_STRAIGHT_S and scale.sigma <= profile.estimator.speed_scale_sigma
    )
    if moving_s >= MIN_MOVING_S and turning_s >= MIN_TURNING_S:
        return _calibrate_fully(
            profile,
            drive,
            spans,
            scale,
            scale_measured,
            turning,
            ratio_range,
            noise,
            progress,
            method=method,
        )
    if scale.straight_s < MIN_STRAIGHT_S:
        raise _refusal(moving_s, turning_s, scale.straight_s)
    short = f"{moving_s:.0f} s above {MIN_SPEED_MPS:.0f} m/s with GPS, {MIN_MOVING_S:.0f} s needed"
    straight = (
        f"{turning_s:.0f} s of turning tighter than a 200 m radius, {MIN_TURNING_S:.0f} s needed"
    )
    why = {
        (True, True): f"drive too short and too straight: {short}; {straight}",
        (True, False): f"drive too short: {short}",
        (False, True): f"drive too straight: {straight}",
    }[(moving_s < MIN_MOVING_S, turning_s < MIN_TURNING_S)]
    return _calibrate_straight(
        profile, drive, spans, scale, scale_measured, turning_s, why, noise, progress, method=method
    )


def _calibrate_straight(
    profile: VehicleProfile,
    drive: Drive,
    spans: Spans,
    scale: _SpeedScale,
    scale_measured: bool,
    turning_s: float,
    why: str,
    noise: bool,
    progress: Callable[[int], None],
    *,
    method: Method,
) -> CalibrationResult:
    """Speed scale and offset, the profile's ratio held.

    The offset's standard error: the fit's, one span's worth of overlapping spans counted as one,
    and the bias a ratio wrong by the ratio's prior (a curvature gain g) leaves,
    g (w - delta0), w = sum(M_1 M_0) / sum(M_0^2) the drive's mean wheel angle."""
    ok = spans.valid
    s = scale.value if scale_measured else profile.speed_scale
    gain = s / (profile.steering_ratio * profile.wheelbase_m)
    m0, m1 = spans.moment(0)[ok], spans.moment(1)[ok]
    (c,), rms = _robust_lstsq(m0[:, None], spans.heading_change_rad[ok] - gain * m1)
    offset_rad = -c / gain
    statistical = float(_standard_errors(m0[:, None], rms, spans.fix_period_s)[0]) / gain
    mean_wheel = float(np.sum(m1 * m0) / np.sum(m0**2))
    gain_sigma = profile.priors.gain_sigma
    offset_sigma = math.hypot(statistical, gain_sigma * (mean_wheel - offset_rad))
    offset_sigma_deg = math.degrees(offset_sigma)
    offset_measured = offset_sigma_deg <= profile.estimator.offset_sigma_deg
    measured: set[CalibratedFigure] = set()
    if offset_measured:
        measured.add("steering_offset_deg")
    if scale_measured:
        measured.add("speed_scale")
    fitted = replace(
        profile,
        steering_offset_deg=math.degrees(offset_rad)
        if offset_measured
        else profile.steering_offset_deg,
        speed_scale=s,
        # What the written profile will claim (``CalibrationResult.calibrated``), for the noise
        # figures' priors: the figures measured, and the profile's others, kept.
        calibrated=frozenset(measured) | profile.calibrated,
    )
    held = held_at(drive, SEARCH_CAN_PERIOD_S)
    return CalibrationResult(
        steering_ratio=profile.steering_ratio,
        steering_ratio_least_squares=None,
        steering_offset_deg=fitted.steering_offset_deg,
        steering_offset_least_squares_deg=math.degrees(offset_rad),
        speed_scale=fitted.speed_scale,
        regression_coeffs=profile.regression_coeffs,
        heading_rms_deg=math.degrees(rms),
        spans=int(np.sum(ok)),
        turning_s=turning_s,
        # On the drive held as the full path's sweep holds it, for the same figures.
        before_kinematic=reconstruction_error(profile, held),
        after_kinematic=reconstruction_error(fitted, held),
        after_regression=None,
        sweep=(),
        noise=estimate_noise(fitted, drive, method, progress=progress) if noise else None,
        measured=frozenset(measured),
        kept=frozenset(CALIBRATED_FIGURES) - measured,
        straight_s=scale.straight_s,
        speed_scale_sigma=scale.sigma,
        steering_offset_sigma_deg=offset_sigma_deg,
        partial_reason=why,
    )


def _calibrate_fully(
    profile: VehicleProfile,
    drive: Drive,
    spans: Spans,
    speed: _SpeedScale,
    scale_measured: bool,
    turning: np.ndarray,
    ratio_range: tuple[float, float],
    noise: bool,
    progress: Callable[[int], None],
    *,
    method: Method,
) -> CalibrationResult:
    ok = spans.valid
    target = spans.heading_change_rad[ok]
    (a, b), _ = _robust_lstsq(np.column_stack([spans.moment(1)[ok], spans.moment(0)[ok]]), target)
    # The ratio where it is observable: on the turning spans, the offset held at all the spans'.
    # On straights the wheel hardly leaves centre and its resolution is noise in the regressor,
    # which biases a fit over every span low in gain (errors in variables; design.md).
    turned = spans.moment(1, -b / a if a > 0 else 0.0)[turning][:, None]
    (a_turning,), rms_turning = _robust_lstsq(turned, spans.heading_change_rad[turning])
    if a <= 0 or a_turning <= 0:
        flip = "right" if profile.steering.positive == "left" else "left"
        raise CalibrationError(
            "the steering sign looks inverted (the car turns against the wheel): set "
            f'positive = "{flip}" under [can.steering] and calibrate again'
        )
    ratio_ls = 1.0 / (a_turning * profile.wheelbase_m)
    ls_sigma = float(_standard_errors(turned, rms_turning, spans.fix_period_s)[0]) / a_turning
    offset_ls_deg = math.degrees(-b / a)
    offset_deg = offset_ls_deg
    scale = speed.value

    sweep: dict[tuple[float, float], ErrorFigures] = {}
    searched = held_at(drive, SEARCH_CAN_PERIOD_S)

    def replayed(r: float, offset: float) -> ErrorFigures:
        key = (round(r, 3), round(offset, 3))
        if key not in sweep:
            trial = replace(
                profile, steering_ratio=key[0], steering_offset_deg=key[1], speed_scale=scale
            )
            sweep[key] = reconstruction_error(trial, searched)
        return sweep[key]

    def at_offset(offset: float) -> Callable[[float], float]:
        return lambda r: replayed(r, offset).mean_m

    def at_ratio(r: float) -> Callable[[float], float]:
        return lambda offset: replayed(r, offset).mean_m

    # The paper's sweep over r, then the offset around the LS value, then both refined: each a
    # golden-section search down to the resolution of the paper's grid (0.05 and 0.1 deg).
    lo, hi = min(ratio_range[0], ratio_ls * 0.9), max(ratio_range[1], ratio_ls * 1.1)
    ratio = golden_minimum(at_offset(offset_deg), lo, hi, RATIO_RESOLUTION)
    offset_deg = golden_minimum(
        at_ratio(ratio), offset_deg - 5.0, offset_deg + 5.0, OFFSET_RESOLUTION_DEG
    )
    ratio = golden_minimum(at_offset(offset_deg), ratio - 0.5, ratio + 0.5, RATIO_RESOLUTION)
    offset_deg = golden_minimum(
        at_ratio(ratio), offset_deg - 0.5, offset_deg + 0.5, OFFSET_RESOLUTION_DEG
    )
    best, offset_deg = round(ratio, 3), round(offset_deg, 3)
    offset_rad = math.radians(offset_deg)
    swept = best
    prior = profile.estimator.gain_sigma
    # The sweep's ratio where it agrees with least squares within the calibrated prior; else
    # least squares' where it alone is that precise (the sweep's error is mostly the straights',
    # which hardly see the ratio); else the profile's stays, as on a drive without turns. The
    # offset is the sweep's whichever is written: the straights that set it hardly see the ratio
    # (on the IDF drives the offsets at 15 and at the sweep's 19.4 are 0.01-0.02 deg apart).
    ratio_sigma = math.hypot(ls_sigma, math.log(swept / ratio_ls))
    ratio_source: RatioSource = "sweep"
    if ratio_sigma > prior and ls_sigma <= prior:
        ratio_source, ratio_sigma, best = "least_squares", ls_sigma, round(ratio_ls, 3)
    elif ratio_sigma > prior:
        ratio_source, best = "profile", profile.steering_ratio
    ratio_measured = ratio_source != "profile"
    # Method II's moments are in CAN metres; the scale turns them into true ones.
    features = np.column_stack([scale * spans.moment(k, offset_rad)[ok] for k in range(DEGREE + 1)])
    coeffs, rms = _robust_lstsq(features, target)
    regression = tuple(float(c) for c in coeffs)
    measured = set(CALIBRATED_FIGURES)
    if not scale_measured:
        measured.remove("speed_scale")
    if not ratio_measured:
        measured.remove("steering_ratio")
    # A ratio this drive kept stays as calibrated as the profile had it (the scale and the offset
    # are written either way).
    kept: frozenset[CalibratedFigure] = (
        frozenset() if ratio_measured else frozenset({"steering_ratio"})
    )
    fitted = replace(
        profile,
        steering_ratio=best,
        steering_offset_deg=offset_deg,
        speed_scale=scale,
        regression_coeffs=regression,
        # The noise figures are estimated under the priors the written profile will claim.
        calibrated=frozenset(measured) | (profile.calibrated & kept),
    )
    why = (
        ""
        if ratio_measured
        else f"least squares on the turns {ratio_ls:.2f} +- {100.0 * ls_sigma:.0f} %, the sweep "
        f"{swept:.2f}: over the calibrated prior's {100.0 * prior:.0f} %; calibrate on a drive "
        "with more junctions, or let `canspoofd commission` learn it"
    )
    return CalibrationResult(
        steering_ratio=best,
        steering_ratio_least_squares=ratio_ls,
        steering_ratio_swept=swept,
        steering_offset_deg=offset_deg,
        steering_offset_least_squares_deg=offset_ls_deg,
        speed_scale=scale,
        regression_coeffs=regression,
        heading_rms_deg=math.degrees(rms),
        spans=int(np.sum(ok)),
        turning_s=float(np.sum(turning)) * spans.fix_period_s,
        # On the drive as the sweep replays it (its error within millimetres of the drive as
        # recorded, at a quarter of the cost), the fitted car's Method I error the sweep's own.
        before_kinematic=reconstruction_error(profile, searched),
        after_kinematic=replayed(best, offset_deg),
        after_regression=reconstruction_error(fitted, searched, "regression"),
        sweep=tuple(sorted((key, figures.mean_m) for key, figures in sweep.items())),
        noise=estimate_noise(fitted, drive, method, progress=progress) if noise else None,
        measured=frozenset(measured),
        kept=kept,
        straight_s=speed.straight_s,
        speed_scale_sigma=speed.sigma,
        steering_ratio_sigma=ratio_sigma,
        steering_ratio_source=ratio_source,
        partial_reason=why,
    )
