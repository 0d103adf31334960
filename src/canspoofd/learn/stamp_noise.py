"""How far a drive's fix stamps stray from the receiver's epochs: the estimator's timing noise.

A receiver computes its fixes on a fixed grid of epochs (1-20 Hz, on GPS time). Its own UTC is
that epoch; a logger that stamps each sentence as it arrives adds the serial link's delay, which
jitters and, on the IDF logger, steps by a quarter of a second for tens of fixes at a time. A fix
stamped e seconds off its epoch is v e metres along the track from where the filter looks for it
(``EstimatorConfig.gps_time_sigma_s``, canspoofd.core.estimator.ekf).

The grid is the drive's own: its period T the receiver's rate nearest the median interval, each
fix's epoch index n_i its nearest grid point (a missed fix or a logger gap skips indices), and
the grid t = a + b n the least-squares line through the stamps, so a constant offset (the
receiver's latency, which the filter learns) and a logger clock's rate leave no residual. The
figure is the residuals' root mean square: the steps are the logger's to make, so they are in it.

A noise statistic of a drive whose GPS is trusted, as ``calibrate``'s other figures: learned from
live input it would be the spoofer's to widen. It is capped at ``MAX_TIME_SIGMA_S``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from canspoofd.model.profile import VehicleProfile

# Past this, a 30 m jump along the track at 30 m/s (108 km/h) is inside the position test's own
# radius (sqrt(gate) times its sigma, 5.7 sigma at 1e-7): the detector could not keep its
# promise, nor vouch for the car at motorway speeds.
MAX_TIME_SIGMA_S = 0.15
# Fewer stamps than this say little of a logger's steps, which last tens of fixes.
MIN_FIXES = 60
# How many fixes the grid's offset is followed over while epochs are counted: slower than a
# logger's steps, faster than any clock's rate moves it by half a period.
OFFSET_FIXES = 50


@dataclass(frozen=True, slots=True)
class StampNoise:
    """The drive's stamps against its receiver's grid: the figure and what it was measured on."""

    sigma_s: float  # the residuals' root mean square, capped at MAX_TIME_SIGMA_S
    measured_s: float  # ... uncapped
    period_s: float  # the grid's period T
    fixes: int

    @property
    def capped(self) -> bool:
        # Past the cap, not merely rounded down to the millisecond sigma_s is kept to.
        return self.measured_s > MAX_TIME_SIGMA_S


def measure_stamp_noise(times: Sequence[float]) -> StampNoise | None:
    """The fix stamps ``times`` (in order) against their least-squares grid; None for fewer than
    ``MIN_FIXES`` distinct stamps."""
    t = np.unique(np.asarray(times, dtype=float))
    if len(t) < MIN_FIXES:
        return None
    period_s = _receiver_period(float(np.median(np.diff(t))))
    index = _epochs(t, period_s)
    design = np.column_stack([np.ones_like(index), index])
    coef, *_ = np.linalg.lstsq(design, t - t[0], rcond=None)
    residual = (t - t[0]) - design @ coef
    measured_s = float(np.sqrt(np.mean(residual * residual)))
    return StampNoise(
        sigma_s=min(round(measured_s, 3), MAX_TIME_SIGMA_S),
        measured_s=measured_s,
        period_s=period_s,
        fixes=len(t),
    )


def _receiver_period(median_s: float) -> float:
    """The receiver's output period nearest the stamps' median interval: receivers compute at a
    whole number of hertz (1-20), or once every whole number of seconds. Jittered stamps move the
    median (1.1 s for stamps alternately 0 and 0.1 s late), and a grid 10 % off its period
    assigns the wrong epoch within five fixes."""
    if median_s >= 1.0:
        return float(round(median_s))
    return 1.0 / max(1, round(1.0 / median_s))


def _epochs(t: np.ndarray, period_s: float) -> np.ndarray:
    """Each stamp's epoch index: the nearest point of the grid, whose offset is followed slowly
    (over ``OFFSET_FIXES``) so that a clock's rate does not walk it off. Counting intervals would
    not do: stamps 0.3 s late, on time and 0.3 s early make intervals of 1.3 and 0.7 s... and
    0.4, none of them a whole period. A stamp over half a period off is taken for its
    neighbour's epoch: nothing can tell the two apart."""
    index = np.zeros(len(t))
    offset_s = 0.0
    for i in range(1, len(t)):
        since_s = t[i] - t[0]
        index[i] = n = round((since_s - offset_s) / period_s)
        offset_s += (since_s - n * period_s - offset_s) / OFFSET_FIXES
    return index


def with_stamp_noise(profile: VehicleProfile, noise: StampNoise | None) -> VehicleProfile:
    """``profile`` with its ``[estimator] gps_time_sigma_s`` the measured figure (unchanged when
    there was none)."""
    if noise is None:
        return profile
    return replace(profile, estimator=replace(profile.estimator, gps_time_sigma_s=noise.sigma_s))
