"""Online calibration while GPS is trusted: steering ratio, steering offset, speed scale.

The offline calibration's span idea (calibration.py), made streaming. Between
two trusted fixes about ``SPAN_S`` apart, GPS gives the heading change (the
headings of ~1 s chords centred on the two fixes) and CAN gives the moments

    M_k = integral of v * delta^k dt      (raw CAN speed and wheel, held between samples)

kept as running integrals, so a span's moments are the difference of two
snapshots taken at its fixes. Method I, small angles, with the speed scale s:

    d(theta) = s (M_1 - delta0 M_0) / (r l)  =  a M_1 + b M_0,   a = s / (r l),  b = -a delta0

a and b come from exponentially weighted normal equations (recursive least
squares with a forgetting factor, the forgetting driven by learning time, not
wall time, so a parked car forgets nothing). The speed scale is a weighted
ratio estimator on straight spans: sum(w * GPS distance) / sum(w * CAN distance),
weights by the CAN distance (slow spans, where receiver noise dominates,
count little) and forgotten the same way.

Where the model is valid, and only there:
- heading spans: mean CAN speed over ``MIN_HEADING_SPEED_MPS`` (3 m/s, as
  calibration.py: below it a 1 s GPS chord is a few metres long and its
  heading is mostly receiver noise);
- speed-scale spans: mean speed over ``MIN_SPEED_MPS`` (about 1 m/s: the
  model itself holds there, and the CAN-distance weighting already makes
  such slow spans count little), heading change under 5 deg;
- a wheel angle within ``MAX_WHEEL_DEG`` (360 deg, one turn) of centre all
  along the span: moderate steering. A tighter bound leaves too little
  turning on an urban grid, whose corners take 200-400 deg of wheel (at
  90 deg a simulated ratio of 15 still reads 12.3 after 4 minutes). Up to one
  turn the small-angle error (3 % at 360 deg, r = 15) is taken off each span's
  target with the current estimate (sin x = x - x^3/6).

Anti-poisoning: a span is learned only if every fix it touches was fed as
trusted while not frozen. An untrusted fix, a freeze, a GPS gap or a CAN gap
empties the span buffer, so learning restarts only from fixes after it. Once
the estimate is valid, a span whose residual is far outside the running
residual spread is skipped (counted). Estimates are clamped to
[0.5, 2] x the profile's ratio, the profile's offset +- 15 deg and
[0.9, 1.1] x the profile's speed scale. The ratio and offset are reported only
after ``MIN_TURNING_S`` of turning spans (the speed scale after
``MIN_STRAIGHT_S`` of straight ones); until then the prior (the profile's
values, or what a state file restored) is reported.

Pure and deterministic: no clock, no files; the same inputs give the same output.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

from canspoofd.model.geo import LocalFrame, wrap_pi
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample

SPAN_S = 3.0
CHORD_HALF_S = 0.5
MIN_CHORD_M = 2.0
MIN_HEADING_SPEED_MPS = 3.0
MIN_SPEED_MPS = 1.0
MAX_WHEEL_DEG = 360.0
STRAIGHT_SPAN_RAD = math.radians(5.0)
TURN_CURVATURE_PER_M = 1.0 / 200.0
MIN_TURNING_S = 10.0
MIN_STRAIGHT_S = 20.0
# Time constant of the forgetting, in seconds of learning: about 15 minutes of valid spans.
FORGET_TAU_S = 900.0
RATIO_BOUNDS = (0.5, 2.0)
OFFSET_BOUND_DEG = 15.0
SCALE_BOUNDS = (0.9, 1.1)
# Residual gate once valid: this many running RMS, plus a floor (rad) for receiver noise.
RESIDUAL_GATE_SIGMAS = 4.0
RESIDUAL_FLOOR_RAD = math.radians(2.0)
MAX_CAN_GAP_S = 0.5
# A fix more than this many nominal periods after the previous one breaks the spans.
MAX_FIX_GAP_PERIODS = 2.5


@dataclass(frozen=True, slots=True)
class LearnedCalibration:
    steering_ratio: float
    steering_offset_deg: float
    speed_scale: float
    spans_used: int
    updated_time: float | None  # timestamp of the last learned span; None: nothing learned


@dataclass(frozen=True, slots=True)
class CalibrationBounds:
    """Where learning may take the configured car, each as (low, high), inclusive.

    RATIO_BOUNDS x the profile's ratio, its offset +- OFFSET_BOUND_DEG, SCALE_BOUNDS x its
    speed scale: the learner clamps its estimates to them, and a state file outside them was
    not written by the learner for this profile."""

    steering_ratio: tuple[float, float]
    steering_offset_deg: tuple[float, float]
    speed_scale: tuple[float, float]

    @classmethod
    def around(cls, profile: VehicleProfile) -> CalibrationBounds:
        return cls(
            (RATIO_BOUNDS[0] * profile.steering_ratio, RATIO_BOUNDS[1] * profile.steering_ratio),
            (
                profile.steering_offset_deg - OFFSET_BOUND_DEG,
                profile.steering_offset_deg + OFFSET_BOUND_DEG,
            ),
            (SCALE_BOUNDS[0] * profile.speed_scale, SCALE_BOUNDS[1] * profile.speed_scale),
        )

    def outside(self, calibration: LearnedCalibration) -> list[str]:
        """The names of the values that are not finite or not within their bounds."""
        values = {
            "steering_ratio": calibration.steering_ratio,
            "steering_offset_deg": calibration.steering_offset_deg,
            "speed_scale": calibration.speed_scale,
        }
        return [
            name
            for name, value in values.items()
            if not (
                math.isfinite(value) and getattr(self, name)[0] <= value <= getattr(self, name)[1]
            )
        ]


@dataclass(slots=True)
class _FixRecord:
    time: float
    x_m: float  # in the local frame of the first fix (geo.LocalFrame)
    y_m: float
    m0: float  # running integral of v dt at the fix time
    m1: float  # running integral of v * delta dt
    m2: float  # ... of v * delta^2 dt
    m3: float  # ... of v * delta^3 dt
    peak_wheel_rad: float  # max |delta| since the previous fix (held value included)
    can_ok: bool  # CAN present, with no gap over MAX_CAN_GAP_S, since the previous fix
    heading_rad: float | None = None  # heading of the chord centred here, when computed


def _delta_m(a: _FixRecord, b: _FixRecord) -> tuple[float, float]:
    return b.x_m - a.x_m, b.y_m - a.y_m


def _moments_over(speed: float, wheel: float, dt: float) -> tuple[float, float, float, float]:
    """(v, v delta, v delta^2, v delta^3) dt over a hold of ``dt`` at speed v and wheel delta."""
    v, d = speed * dt, wheel
    return v, v * d, v * d * d, v * d * d * d


class OnlineCalibrator:
    def __init__(self, profile: VehicleProfile, *, prior: LearnedCalibration | None = None) -> None:
        """``profile`` is the profile as configured (the bounds are relative to it); ``prior``
        what a state file restored, reported until this run's own estimate is valid."""
        self.profile = profile
        self.bounds = CalibrationBounds.around(profile)
        self._ratio_bounds = self.bounds.steering_ratio
        self._offset_bounds = self.bounds.steering_offset_deg
        self._scale_bounds = self.bounds.speed_scale
        if prior is not None:
            prior = LearnedCalibration(
                self._clamp_ratio(prior.steering_ratio),
                self._clamp_offset(prior.steering_offset_deg),
                self._clamp_scale(prior.speed_scale),
                prior.spans_used,
                prior.updated_time,
            )
        self._prior = prior
        self.counts: Counter[str] = Counter()
        self.frozen = False
        self.freeze_reason: str | None = None
        # CAN running integrals (raw speed, raw wheel angle), zero-order hold.
        self._can_time: float | None = None
        self._speed: float | None = None
        self._wheel: float | None = None
        self._m = [0.0, 0.0, 0.0, 0.0]
        self._peak = 0.0
        self._can_ok = True
        self._fixes: deque[_FixRecord] = deque()
        self._frame: LocalFrame | None = None
        # Exponentially weighted normal equations for (a, b), and the ratio estimator's sums.
        self._saa = self._sab = self._sbb = self._say = self._sby = 0.0
        self._syy = 0.0
        self._sw = 0.0
        self._turning_s = 0.0
        self._gps_dist = self._can_dist = 0.0
        self._straight_s = 0.0
        self._last_span_time: float | None = None
        self._spans_used = 0
        self._updated_time: float | None = None

    # -- inputs ---------------------------------------------------------------------------

    def feed_sample(self, sample: CanSample) -> None:
        if self._can_time is not None:
            if sample.time < self._can_time:
                self.counts["can_time_backwards"] += 1
                return
            self._advance(sample.time - self._can_time)
        self._can_time = sample.time
        if isinstance(sample, SpeedSample):
            self._speed = sample.speed_mps
        else:
            self._wheel = sample.steering_wheel_rad
            self._peak = max(self._peak, abs(sample.steering_wheel_rad))

    def feed_fix(self, fix: GpsFix, trusted: bool) -> None:
        if not trusted or self.frozen:
            self.counts["fixes_untrusted" if not trusted else "fixes_while_frozen"] += 1
            self._break()
            return
        if self._fixes and fix.time <= self._fixes[-1].time:
            self.counts["fix_time_backwards"] += 1
            self._break()
            return
        can_time, speed, wheel = self._can_time, self._speed, self._wheel
        if can_time is None or speed is None or wheel is None or fix.time < can_time:
            self.counts["fixes_without_can"] += 1
            self._break()
            return
        # The running integrals carried on the held values to the fix.
        held = _moments_over(speed, wheel, fix.time - can_time)
        m0, m1, m2, m3 = (m + x for m, x in zip(self._m, held, strict=True))
        can_ok = self._can_ok and fix.time - can_time <= MAX_CAN_GAP_S
        if self._frame is None:
            self._frame = LocalFrame(fix.lat_deg, fix.lon_deg)
        x_m, y_m = self._frame.to_xy(fix.lat_deg, fix.lon_deg)
        record = _FixRecord(fix.time, x_m, y_m, m0, m1, m2, m3, self._peak, can_ok)
        if self._fixes:
            period = self._period()
            if (
                period is not None
                and fix.time - self._fixes[-1].time > MAX_FIX_GAP_PERIODS * period
            ):
                self.counts["fix_gaps"] += 1
                self._fixes.clear()
        self._fixes.append(record)
        # The next interval starts with the held values.
        self._peak = abs(wheel)
        self._can_ok = True
        self._on_fix()

    def freeze(self, reason: str) -> None:
        """Stop learning (something looks suspicious): spans touching anything before thaw() are
        dropped."""
        if not self.frozen:
            self.counts["freezes"] += 1
        self.frozen = True
        self.freeze_reason = reason
        self._break()

    def thaw(self) -> None:
        self.frozen = False
        self.freeze_reason = None
        self._break()

    # -- output ---------------------------------------------------------------------------

    @property
    def steering_valid(self) -> bool:
        return self._turning_s >= MIN_TURNING_S and self._solve() is not None

    @property
    def scale_valid(self) -> bool:
        return self._straight_s >= MIN_STRAIGHT_S and self._can_dist > 0.0

    @property
    def turning_s(self) -> float:
        return self._turning_s

    def current(self) -> LearnedCalibration:
        prior = self._prior
        scale = (
            self._clamp_scale(self._gps_dist / self._can_dist)
            if self.scale_valid
            else prior.speed_scale
            if prior
            else self.profile.speed_scale
        )
        ratio = prior.steering_ratio if prior else self.profile.steering_ratio
        offset = prior.steering_offset_deg if prior else self.profile.steering_offset_deg
        if self._turning_s >= MIN_TURNING_S and (ab := self._solve()) is not None:
            a, b = ab
            ratio = self._clamp_ratio(scale / (a * self.profile.wheelbase_m))
            offset = self._clamp_offset(math.degrees(-b / a))
        if self._spans_used == 0 and prior is not None:
            return prior
        return LearnedCalibration(
            ratio,
            offset,
            scale,
            self._spans_used + (prior.spans_used if prior else 0),
            self._updated_time
            if self._updated_time is not None
            else (prior.updated_time if prior else None),
        )

    # -- internals ------------------------------------------------------------------------

    def _clamp_ratio(self, r: float) -> float:
        return (
            min(max(r, self._ratio_bounds[0]), self._ratio_bounds[1])
            if math.isfinite(r)
            else self.profile.steering_ratio
        )

    def _clamp_offset(self, o: float) -> float:
        return (
            min(max(o, self._offset_bounds[0]), self._offset_bounds[1])
            if math.isfinite(o)
            else self.profile.steering_offset_deg
        )

    def _clamp_scale(self, s: float) -> float:
        return (
            min(max(s, self._scale_bounds[0]), self._scale_bounds[1])
            if math.isfinite(s)
            else self.profile.speed_scale
        )

    def _advance(self, dt: float) -> None:
        """The held values integrated over the ``dt`` since the last CAN sample."""
        if self._speed is not None and self._wheel is not None:
            for k, value in enumerate(_moments_over(self._speed, self._wheel, dt)):
                self._m[k] += value
        if dt > MAX_CAN_GAP_S:
            self.counts["can_gaps"] += 1
            self._can_ok = False

    def _break(self) -> None:
        self._fixes.clear()

    def _period(self) -> float | None:
        fixes = self._fixes
        if len(fixes) < 2:
            return None
        n = min(len(fixes) - 1, 10)
        gaps = sorted(fixes[-i].time - fixes[-i - 1].time for i in range(1, n + 1))
        return gaps[len(gaps) // 2]

    def _on_fix(self) -> None:
        period = self._period()
        if period is None or period <= 0.0:
            return
        h = max(1, round(CHORD_HALF_S / period))
        m = max(1, round(SPAN_S / period))
        fixes = self._fixes
        n = len(fixes) - 1
        c = n - h
        if c - h >= 0:
            dx, dy = _delta_m(fixes[c - h], fixes[n])
            fixes[c].heading_rad = math.atan2(dy, dx) if math.hypot(dx, dy) > MIN_CHORD_M else None
        # Only what a future span can still need is kept.
        while len(fixes) > 2 * h + m + 2:
            fixes.popleft()
            c -= 1
        a = c - m
        if a - h < 0:
            return
        self._span(fixes[a], fixes[c], [fixes[i] for i in range(a + 1, c + 1)])

    def _span(self, start: _FixRecord, end: _FixRecord, inside: list[_FixRecord]) -> None:
        self.counts["spans"] += 1
        duration = end.time - start.time
        if start.heading_rad is None or end.heading_rad is None:
            self.counts["spans_short_chord"] += 1
            return
        if not all(r.can_ok for r in inside) or duration <= 0.0 or duration > 3.0 * SPAN_S:
            self.counts["spans_can_gap"] += 1
            return
        if max(r.peak_wheel_rad for r in inside) > math.radians(MAX_WHEEL_DEG):
            self.counts["spans_steering"] += 1
            return
        m0, m1 = end.m0 - start.m0, end.m1 - start.m1
        if m0 <= MIN_SPEED_MPS * duration:
            self.counts["spans_slow"] += 1
            return
        dtheta = wrap_pi(end.heading_rad - start.heading_rad)
        # The linear model's small-angle error, sin(x) = x - x^3/6, taken off the target with the
        # current estimate (a fixed-point iteration): at a 360 deg wheel and r = 15 it is 3 %, a
        # ratio bias.
        now = self.current()
        r, d0 = now.steering_ratio, math.radians(now.steering_offset_deg)
        m2, m3 = end.m2 - start.m2, end.m3 - start.m3
        cubic = m3 - 3.0 * d0 * m2 + 3.0 * d0 * d0 * m1 - d0**3 * m0
        dtheta_linear = dtheta + now.speed_scale * cubic / (6.0 * r**3 * self.profile.wheelbase_m)
        weight_s = min(duration / max(len(inside), 1), 1.0)  # learning time this span stands for
        forget = math.exp(-weight_s / FORGET_TAU_S)
        used = False
        if abs(dtheta) < STRAIGHT_SPAN_RAD:
            dx, dy = _delta_m(start, end)
            self._gps_dist = forget * self._gps_dist + math.hypot(dx, dy)
            self._can_dist = forget * self._can_dist + m0
            self._straight_s = forget * self._straight_s + weight_s
            used = True
        if m0 > MIN_HEADING_SPEED_MPS * duration:
            if self._heading_update(m0, m1, dtheta_linear, forget, weight_s):
                used = True
        else:
            self.counts["spans_slow_heading"] += 1
        if used:
            self._spans_used += 1
            self._updated_time = end.time
            self.counts["spans_used"] += 1

    def _heading_update(
        self, m0: float, m1: float, dtheta: float, forget: float, weight_s: float
    ) -> bool:
        if self._turning_s >= MIN_TURNING_S and (ab := self._solve()) is not None:
            a, b = ab
            resid = dtheta - (a * m1 + b * m0)
            # The weighted residual sum of squares of the least-squares fit itself.
            sse = max(self._syy - a * self._say - b * self._sby, 0.0)
            rms = math.sqrt(sse / self._sw) if self._sw > 0 else 0.0
            if abs(resid) > RESIDUAL_GATE_SIGMAS * rms + RESIDUAL_FLOOR_RAD:
                self.counts["spans_outlier"] += 1
                return False
        self._saa = forget * self._saa + m1 * m1
        self._sab = forget * self._sab + m1 * m0
        self._sbb = forget * self._sbb + m0 * m0
        self._say = forget * self._say + m1 * dtheta
        self._sby = forget * self._sby + m0 * dtheta
        self._syy = forget * self._syy + dtheta * dtheta
        self._sw = forget * self._sw + 1.0
        turning = abs(dtheta) / m0 > TURN_CURVATURE_PER_M
        self._turning_s = forget * self._turning_s + (weight_s if turning else 0.0)
        return True

    def _solve(self) -> tuple[float, float] | None:
        det = self._saa * self._sbb - self._sab * self._sab
        if not det > 1e-9 * max(self._saa * self._sbb, 1e-300):
            return None
        a = (self._say * self._sbb - self._sby * self._sab) / det
        b = (self._saa * self._sby - self._sab * self._say) / det
        if not (math.isfinite(a) and math.isfinite(b)) or a <= 0.0:
            return (
                None  # a <= 0: the car turns against the wheel (inverted sign), nothing to report
            )
        return a, b
