"""The noise figures the gates rest on, by maximum likelihood on a drive where GPS is trusted.

The estimator's covariance comes from a few figures (canspoofd.core.estimator.ekf): the receiver's
white noise (times HDOP) and wandering bias, and the model's error in turns (a fraction of
the yaw rate) and slip per metre. On a clean drive every fix is taken (no gate). If the
figures are right, each innovation r the detector tests (the fix against the filter, and
against each dead-reckoning run of the bank) is Gaussian with its own S = H P H^T + R:

    log L = -1/2 sum (r^T S^-1 r + log det S + 2 log 2 pi)

The runs' innovations at one fix share its noise, and fixes closer than the receiver's
correlation time share theirs, so this is a composite likelihood: its maximum is a consistent
estimate, but it counts each fix several times. Only one fix per ``gps_noise_tau_s`` is used,
and a likelihood ratio is divided by the innovations per fix before it is believed.

Each evaluation of log L is a replay of the drive, so the search takes as few as it can:
Newton steps in u = ln(figure), from log L at the current figures and at each figure halved
and doubled (h = ln 2 either way),

    du = h (L(+h) - L(-h)) / (2 (2 L(0) - L(+h) - L(-h)))

for every figure at once (at most 2h, that far towards the higher side where log L is not
concave), halved while it does not pay, until no step is over the larger of 2^(1/8) (half the
finest step of a factor-2^(1/4) ascent) and half its figure's sigma_u below: the figures are
then those last probed. The same probes say whether the
drive pins a figure down, and how well (a figure that moves log L by less than the bar below
whether halved or doubled is held at the profile's value at once, not walked to a bound).
A figure it does not pin down (a straight highway says nothing of the error in turns; a figure
at the floor of its range is only bounded) is kept at the profile's value: one where halving or
doubling it costs less than ``IDENTIFIED_LR`` (chi-square(1) at 95 %, halved) per fix's worth
of evidence. The search is local, and log L need not be concave (on one IDF drive it falls
along the error in turns from 0.025 to 0.1 and rises past 0.2): so a figure left unidentified
that log L still sees is scanned once over its range by factors of ``SCAN_FACTOR``, and the
search starts again from the best point inside the range that beats the estimate by the bar:
along that figure alone first (the others held), then with the figures the first search
identified only where that identifies it (one it left unidentified stays the profile's), and
kept if that search identifies the figure too.
The standard error of ln(figure) is that of the likelihood divided by the innovations per fix:

    sigma_u = sqrt(n_per_fix / -L''),   L'' = (L(+h) + L(-h) - 2 L(0)) / h^2

The search replays at most ``SEARCH_SPAN_S`` of the drive, the stretch that turns most
(``turning_stretch``: the figures are the receiver's and the model's, not the road's, so a longer
drive only narrows sigma_u, but only turns show the model's error in turns), with the
CAN signals held at ``SEARCH_CAN_PERIOD_S`` between samples: the Euler step and the hold terms
of Q are then those of a 25 Hz bus, which moves log L by 0.2 % and the figures by well under
their sigma (docs/development.md, "Calibration speed"). This is how the gates' covariances come
from data, as the paper fitted r = 12.4 on its drives, rather than from trying figures until a
test passes. The mean NIS at the estimate checks it: 2 when S describes the innovations.
The fix stamps' timing noise is measured first, on the whole drive (``learn/stamp_noise.py``), and
the search runs with it in the gates; ``NoiseEstimate.apply`` writes it too.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from canspoofd.core.engine import Engine, Method
from canspoofd.core.estimator.ekf import Assessment
from canspoofd.core.pipeline import Verdict
from canspoofd.errors import CalibrationError
from canspoofd.learn.stamp_noise import StampNoise, measure_stamp_noise, with_stamp_noise
from canspoofd.model.profile import EstimatorConfig, VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample
from canspoofd.offline.replay import Drive, replay_drive

# What is estimated, and the range it may take.
FIGURES: dict[str, tuple[float, float]] = {
    "gps_white_sigma_m": (0.02, 20.0),
    "gps_bias_sigma_m": (0.02, 30.0),
    "yaw_model_rel": (0.005, 1.0),
    "slip_m2_per_m": (1e-4, 1.0),
}
PROBE = math.log(2.0)
# A move under half a factor-2^(1/4) step is within the rounding of the old ascent's grid.
CONVERGED_U = math.log(2.0) / 8.0
MAX_STEP_U = 2.0 * PROBE
MAX_PASSES = 8
# The scan of a figure left unidentified (estimate_noise): two probes' worth per step.
SCAN_FACTOR = 4.0
IDENTIFIED_LR = 3.84 / 2.0
MIN_FIXES = 30
# Ten minutes of fixes: about 600 innovations' worth of fixes at 1 Hz, 3,000 with the bank.
SEARCH_SPAN_S = 600.0
# 25 Hz: a car's speed and wheel angle change little in 40 ms (the bus sends them at 50-100 Hz).
SEARCH_CAN_PERIOD_S = 0.04
# The grid the searched stretch starts on, and the longest steering interval it counts (a logger's
# gap is not a turn).
TURNING_STEP_S = 30.0
TURNING_MAX_DT_S = 1.0


@dataclass(frozen=True, slots=True)
class Likelihood:
    log_likelihood: float
    fixes: int
    innovations: int
    mean_nis: float  # 2 when S describes the innovations


@dataclass(frozen=True, slots=True)
class NoiseEstimate:
    figures: dict[str, float]  # the estimate; a figure not identified keeps the profile's value
    identified: tuple[str, ...]
    at_estimate: Likelihood
    at_profile: Likelihood
    evaluations: int  # replays of the drive
    # Standard error of ln(figure) for each identified figure (the module's docstring).
    sigma_log: dict[str, float] = field(default_factory=dict)
    searched_s: float = math.nan  # how much of the drive the search replayed
    searched_from_s: float = 0.0  # where it began, from the drive's first fix
    can_period_s: float = 0.0  # the CAN signals' hold period in that replay (0: as recorded)
    # The fix stamps' timing noise, measured first: the search ran with it in the gates.
    stamps: StampNoise | None = None

    def apply(self, profile: VehicleProfile) -> VehicleProfile:
        fitted = replace(profile, estimator=with_figures(profile.estimator, self.figures))
        return with_stamp_noise(fitted, self.stamps)


def with_figures(cfg: EstimatorConfig, figures: dict[str, float]) -> EstimatorConfig:
    # The figures are named at run time (FIGURES), so the fields are not known to the checker.
    changes: dict[str, Any] = {k: _round(v) for k, v in figures.items()}
    return replace(cfg, **changes)


def with_default_figures(profile: VehicleProfile) -> VehicleProfile:
    """The profile with its noise figures back at the defaults: a start no drive was fitted to."""
    default = EstimatorConfig()
    return replace(
        profile,
        estimator=with_figures(profile.estimator, {k: getattr(default, k) for k in FIGURES}),
    )


def _round(value: float) -> float:
    return float(f"{value:.3g}")


def _scaled(values: dict[str, float], name: str, factor: float) -> dict[str, float]:
    """``values`` with one figure scaled, held within its range."""
    lo, hi = FIGURES[name]
    return dict(values, **{name: min(max(values[name] * factor, lo), hi)})


def one_per_correlation_time(drive: Drive, tau_s: float) -> Drive:
    """The fixes at least ``tau_s`` apart: closer ones share their noise."""
    kept: list[GpsFix] = []
    for fix in drive.fixes:
        if not kept or fix.time - kept[-1].time >= tau_s - 1e-3:
            kept.append(fix)
    return replace(drive, fixes=kept)


def held_at(drive: Drive, period_s: float) -> Drive:
    """The drive's CAN signals sampled at most once per ``period_s`` each (speed and steering
    apart), every fix kept: what a bus sending them at 1 / ``period_s`` would have given."""
    if period_s <= 0.0:
        return drive
    last: dict[bool, float] = {}
    kept: list[CanSample] = []
    for sample in drive.samples:
        kind = isinstance(sample, SpeedSample)
        if kind not in last or sample.time - last[kind] >= period_s - 1e-9:
            kept.append(sample)
            last[kind] = sample.time
    return replace(drive, samples=kept)


def turning_stretch(drive: Drive, span_s: float) -> Drive:
    """The ``span_s`` of the drive that turns the most (all of it when shorter).

    Turning is what shows the model's error in turns (``yaw_model_rel``): a stretch of motorway
    says nothing of it, and the profile's value would then stand unmeasured. The receiver's
    figures show on any stretch. Turning is ranked without the model: the sum of |steering-wheel
    angle| times the distance driven, which is the heading change up to the car's constant ratio
    and wheelbase. Stretches start at a fix, on a ``TURNING_STEP_S`` grid from the first; of equal
    ones the earliest (a straight drive gives its first ``span_s``). The ranking reads CAN only,
    never how GPS agreed with it.
    """
    if not drive.fixes or not math.isfinite(span_s):
        return drive
    first, last = drive.fixes[0].time, drive.fixes[-1].time
    if last < first + span_s:
        return drive
    # Cumulative |angle| x distance at each steering sample: the speed held, gaps capped.
    times, turned = [first], [0.0]
    speed, previous = 0.0, None
    for sample in drive.samples:
        if isinstance(sample, SpeedSample):
            speed = sample.speed_mps
            continue
        if previous is not None and sample.time >= first:
            dt = min(sample.time - previous, TURNING_MAX_DT_S)
            times.append(sample.time)
            turned.append(turned[-1] + abs(sample.steering_wheel_rad) * abs(speed) * dt)
        previous = sample.time
    best_start, best = first, -1.0
    start = first
    while start + span_s <= last:
        i = bisect.bisect_left(times, start)
        j = bisect.bisect_left(times, start + span_s)
        amount = turned[max(j - 1, 0)] - turned[max(i - 1, 0)]
        if amount > best:
            best_start, best = start, amount
        start += TURNING_STEP_S
    return drive.between(best_start, best_start + span_s)


def likelihood(profile: VehicleProfile, drive: Drive, method: Method = "kinematic") -> Likelihood:
    """The composite log-likelihood of the drive's innovations, every fix trusted."""
    total, nis_sum, fixes, n = 0.0, 0.0, 0, 0

    def collect(a: Assessment, _: Verdict) -> None:
        nonlocal total, nis_sum, fixes, n
        fixes += 1
        for inn in (a.innovations["position"], *a.bank):
            total -= 0.5 * (inn.nis + inn.log_det_s + inn.dof * math.log(2.0 * math.pi))
            nis_sum += inn.nis
            n += 1

    replay_drive(
        Engine(
            profile=profile,
            method=method,
            detector_name="consistency",
            p_false=0.0,
            on_assessment=collect,
            keep_untested_runs=True,
        ),
        one_per_correlation_time(drive, profile.estimator.gps_noise_tau_s),
    )
    return Likelihood(total, fixes, n, nis_sum / n if n else math.nan)


@dataclass(frozen=True, slots=True)
class _Probe:
    """log L at a figure halved, as it is, and doubled: its Newton step, sigma and evidence."""

    down: float
    here: float
    up: float

    @property
    def curvature(self) -> float:
        return (self.up + self.down - 2.0 * self.here) / (PROBE * PROBE)

    def step_u(self) -> float:
        if self.curvature < 0.0:
            newton = -(self.up - self.down) / (2.0 * PROBE) / self.curvature
            return min(max(newton, -MAX_STEP_U), MAX_STEP_U)
        # Not concave here: a factor 4 towards the higher side.
        return MAX_STEP_U if self.up >= self.down else -MAX_STEP_U

    def flat(self, per_fix: float) -> bool:
        """Halving or doubling the figure moves log L by less than the identification bar."""
        bar = IDENTIFIED_LR * per_fix
        return max(abs(self.up - self.here), abs(self.down - self.here)) < bar

    def evidence(self, per_fix: float) -> float:
        """The smaller fall of log L, per fix's worth of innovations, either way."""
        return min(self.here - self.down, self.here - self.up) / per_fix

    def resolution_u(self, per_fix: float) -> float:
        """The smallest step worth taking: 2^(1/8), or half sigma_u where log L is concave."""
        sigma = self.sigma_u(per_fix)
        return max(CONVERGED_U, sigma / 2.0) if math.isfinite(sigma) else CONVERGED_U

    def sigma_u(self, per_fix: float) -> float:
        return math.sqrt(per_fix / -self.curvature) if self.curvature < 0.0 else math.inf


def estimate_noise(
    profile: VehicleProfile,
    drive: Drive,
    method: Method = "kinematic",
    *,
    figures: tuple[str, ...] = tuple(FIGURES),
    progress: Callable[[int], None] = lambda evaluations: None,
    span_s: float = SEARCH_SPAN_S,
    can_period_s: float = SEARCH_CAN_PERIOD_S,
) -> NoiseEstimate:
    """The maximum-likelihood figures (the module's docstring), on at most ``span_s`` of the
    drive with its CAN held at ``can_period_s`` (``math.inf`` and 0: the whole drive as
    recorded)."""
    # The stamps' timing noise first (learn/stamp_noise.py), on the whole drive given.
    stamps = measure_stamp_noise([f.time for f in drive.fixes])
    profile = with_stamp_noise(profile, stamps)
    searched = held_at(turning_stretch(drive, span_s), can_period_s)
    seen: dict[tuple[float, ...], Likelihood] = {}

    def at(values: dict[str, float]) -> Likelihood:
        key = tuple(_round(values[k]) for k in figures)
        if key not in seen:
            trial = replace(profile, estimator=with_figures(profile.estimator, values))
            seen[key] = likelihood(trial, searched, method)
            progress(len(seen))
        return seen[key]

    def probe(best: dict[str, float], name: str) -> _Probe:
        return _Probe(
            at(_scaled(best, name, 0.5)).log_likelihood,
            at(best).log_likelihood,
            at(_scaled(best, name, 2.0)).log_likelihood,
        )

    def newton_step(best: dict[str, float], steps: dict[str, float]) -> dict[str, float] | None:
        """The figures one Newton step on, halved while it does not pay; None: none pays."""
        for _halving in range(3):
            trial = dict(best)
            for name, du in steps.items():
                trial = _scaled(trial, name, math.exp(du))
            if at(trial).log_likelihood > at(best).log_likelihood + 1e-6:
                return trial
            steps = {name: du / 2.0 for name, du in steps.items()}
        return None

    prior = {k: getattr(profile.estimator, k) for k in figures}
    at_profile = at(prior)
    if at_profile.fixes < MIN_FIXES:
        raise CalibrationError(
            f"the drive gave {at_profile.fixes} fixes a second or more apart with CAN; "
            f"estimating the noise needs at least {MIN_FIXES} (a few minutes' drive)"
        )

    def search(
        origin: dict[str, float], searching: tuple[str, ...] = figures
    ) -> tuple[dict[str, float], tuple[str, ...], dict[str, _Probe], float]:
        """Newton passes from ``origin`` over the figures ``searching`` (the others held): the
        figures, those identified, their last probes and the innovations per fix there. A figure
        the drive does not pin down keeps its value in ``origin``."""
        free, best = tuple(searching), dict(origin)
        converged = False
        for _ in range(MAX_PASSES):
            here = at(best)
            per_fix = here.innovations / here.fixes
            probes = {name: probe(best, name) for name in free}
            # A figure the drive barely sees here is held where the search began from now on.
            flat = [k for k in free if probes[k].flat(per_fix)]
            free = tuple(k for k in free if k not in flat)
            if any(best[k] != origin[k] for k in flat):
                best = dict(best, **{k: origin[k] for k in flat})
                continue  # the other figures' probes were taken at a point left
            steps = {name: probes[name].step_u() for name in free}
            # A step under half its figure's standard error is one the drive cannot tell from none.
            trial = None
            if any(abs(du) > probes[name].resolution_u(per_fix) for name, du in steps.items()):
                trial = newton_step(best, steps)
            if trial is not None:
                best = trial
                continue
            kept = tuple(k for k in free if probes[k].evidence(per_fix) >= IDENTIFIED_LR)
            if kept == free:
                converged = True
                break
            free = kept
            best = {k: (best[k] if k in free else origin[k]) for k in figures}
        if not converged:
            here = at(best)
            per_fix = here.innovations / here.fixes
            probes = {name: probe(best, name) for name in free}
            free = tuple(k for k in free if probes[k].evidence(per_fix) >= IDENTIFIED_LR)
            best = {k: (best[k] if k in free else origin[k]) for k in figures}
        return best, free, probes, per_fix

    best, free, probes, per_fix = search(prior)
    # A figure left unidentified that log L still sees (halving or doubling it moves log L by the
    # bar) may sit in a lower mode of a log L that is not concave, which a local search cannot
    # leave (on one IDF drive the error in turns: log L falls from 0.025 to 0.1 and rises past
    # 0.2). Its range is scanned once by factors of SCAN_FACTOR, the others as found, and the
    # search starts again from the best point inside it that beats the estimate by the bar. That
    # search is kept only if it identifies the figure: a figure merely moved along a slope (a
    # receiver's noise that a minute of highway cannot bound from below) stays where the first
    # search left it, the profile's value.
    restart, top, scanned = None, at(best).log_likelihood + IDENTIFIED_LR * per_fix, ""
    for name in figures:
        if name in free or probe(best, name).flat(per_fix):
            continue
        # Inside the range only: at a bound a figure is bounded, not identified (_Probe.evidence).
        for value in scan_values(name)[1:-1]:
            trial = dict(best, **{name: value})
            if at(trial).log_likelihood > top:
                restart, top, scanned = trial, at(trial).log_likelihood, name
    if restart is not None:
        # The scanned figure alone first, the others held: where it is not identified even so,
        # the restart is dropped for a few replays rather than a whole search's 40.
        alone = search(restart, (scanned,))
        if scanned in alone[1]:
            # The figures the first search identified, and the scanned one: one it left
            # unidentified stays the profile's (walking it along its slope again is most of a
            # restart's replays).
            found = search(alone[0], (*free, scanned))
            if scanned in found[1] and at(found[0]).log_likelihood > at(best).log_likelihood:
                best, free, probes, per_fix = found
    return NoiseEstimate(
        {k: _round(v) for k, v in best.items()},
        free,
        at(best),
        at_profile,
        len(seen),
        sigma_log={k: probes[k].sigma_u(per_fix) for k in free},
        searched_s=_span(searched),
        searched_from_s=searched.fixes[0].time - drive.fixes[0].time if searched.fixes else 0.0,
        can_period_s=can_period_s,
        stamps=stamps,
    )


def scan_values(name: str) -> list[float]:
    """A figure's range by factors of ``SCAN_FACTOR`` from its floor, and its ceiling."""
    lo, hi = FIGURES[name]
    out = [lo]
    while out[-1] * SCAN_FACTOR < hi:
        out.append(out[-1] * SCAN_FACTOR)
    return [*out, hi]


def _span(drive: Drive) -> float:
    return drive.fixes[-1].time - drive.fixes[0].time if drive.fixes else 0.0
