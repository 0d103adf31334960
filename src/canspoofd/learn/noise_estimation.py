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

The figures are found by coordinate ascent of log L in factor-2 steps, then sqrt(2), then
2^(1/4). A figure the drive does not pin down (a straight highway says nothing of the error in
turns; a figure at the floor of its range is only bounded) is kept at the profile's value: one
where halving or doubling it costs less than ``IDENTIFIED_LR`` (chi-square(1) at 95 %, halved)
per fix's worth of evidence. This is how the gates' covariances come from data, as the paper
fitted r = 12.4 on its drives, rather than from trying figures until a test passes. The mean
NIS at the estimate checks it: 2 when S describes the innovations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from canspoofd.core.engine import Engine, Method
from canspoofd.core.estimator.ekf import Assessment
from canspoofd.core.pipeline import Verdict
from canspoofd.errors import CalibrationError
from canspoofd.model.profile import EstimatorConfig, VehicleProfile
from canspoofd.model.samples import GpsFix
from canspoofd.offline.replay import Drive, replay_drive

# What is estimated, and the range it may take.
FIGURES: dict[str, tuple[float, float]] = {
    "gps_white_sigma_m": (0.02, 20.0),
    "gps_bias_sigma_m": (0.02, 30.0),
    "yaw_model_rel": (0.005, 1.0),
    "slip_m2_per_m": (1e-4, 1.0),
}
STEPS = (2.0, math.sqrt(2.0), 2.0**0.25)
IDENTIFIED_LR = 3.84 / 2.0
MIN_FIXES = 30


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

    def apply(self, profile: VehicleProfile) -> VehicleProfile:
        return replace(profile, estimator=with_figures(profile.estimator, self.figures))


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
        ),
        one_per_correlation_time(drive, profile.estimator.gps_noise_tau_s),
    )
    return Likelihood(total, fixes, n, nis_sum / n if n else math.nan)


def estimate_noise(
    profile: VehicleProfile,
    drive: Drive,
    method: Method = "kinematic",
    *,
    figures: tuple[str, ...] = tuple(FIGURES),
    progress: Callable[[int], None] = lambda evaluations: None,
) -> NoiseEstimate:
    seen: dict[tuple[float, ...], Likelihood] = {}

    def at(values: dict[str, float]) -> Likelihood:
        key = tuple(_round(values[k]) for k in figures)
        if key not in seen:
            trial = replace(profile, estimator=with_figures(profile.estimator, values))
            seen[key] = likelihood(trial, drive, method)
            progress(len(seen))
        return seen[key]

    def ascend(start: dict[str, float], free: tuple[str, ...]) -> dict[str, float]:
        best = dict(start)
        for step in STEPS:
            moved = True
            while moved:
                moved = False
                for name in free:
                    for factor in (step, 1.0 / step):
                        while True:  # one way while it pays
                            trial = _scaled(best, name, factor)
                            if (
                                _round(trial[name]) == _round(best[name])
                                or at(trial).log_likelihood <= at(best).log_likelihood + 1e-6
                            ):
                                break
                            best, moved = trial, True
        return best

    prior = {k: getattr(profile.estimator, k) for k in figures}
    at_profile = at(prior)
    if at_profile.fixes < MIN_FIXES:
        raise CalibrationError(
            f"the drive gave {at_profile.fixes} fixes a second or more apart with CAN; "
            f"estimating the noise needs at least {MIN_FIXES} (a few minutes' drive)"
        )

    def identified(best: dict[str, float], name: str) -> bool:
        """The likelihood falls off both ways within a factor of 2: an estimate, not a bound."""
        here = at(best)
        per_fix = here.innovations / here.fixes
        sides = [at(_scaled(best, name, f)).log_likelihood for f in (2.0, 0.5)]
        return min(here.log_likelihood - side for side in sides) / per_fix >= IDENTIFIED_LR

    free = tuple(figures)
    best = ascend(prior, free)
    while True:
        kept = tuple(k for k in free if identified(best, k))
        if kept == free:
            break
        free = kept
        best = ascend({k: (best[k] if k in free else prior[k]) for k in figures}, free)
    return NoiseEstimate(
        {k: _round(v) for k, v in best.items()}, free, at(best), at_profile, len(seen)
    )
