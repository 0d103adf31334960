"""The constant offset of a replayed GPS log's clock against its CAN log's, from the drive itself.

Third-party loggers stamp GPS and CAN with clocks that disagree by a second or so. Live, one
receive clock stamps both, so this is for replay only.

**Sign.** ``offset_s`` is the GPS log's time of an instant less the CAN log's time of the same
instant. A fix stamped t was at t - offset_s on the CAN clock, so applying the offset moves every
fix (and its receiver UTC) by -offset_s. A GPS log whose positions run ahead of the wheels (it
shows a brake or a start before CAN does) has a negative offset: the IDF commute drives come out
at about -0.8 to -1.3 s.

**Equation.** Over a chord of fixes i to j (about ``CHORD_S`` long, across no gap) the GPS speed
and the CAN speed over the same stretch, its ends taken back to the CAN clock by a trial tau, are

    v_g = |p_j - p_i| / (t_j - t_i)
    v_c(tau) = (D(t_j - tau) - D(t_i - tau)) / (t_j - t_i),   D(t) = integral of the CAN speed

Positions alone are enough (a receiver may report no speed). In each segment of ``segment_s``
the offset minimises

    J(tau) = min over s of sum (v_g - s * v_c(tau))^2 = V.V - (V.C)^2 / (C.C)

(s takes up the speed scale and the chord's shortcut through curves) on a grid of
``GRID_STEP_S`` over +-``search_s``, refined by the parabola through the grid's minimum and its
neighbours. The segment's 1-sigma is the least-squares one, sqrt(2 sigma_r^2 / J''), with
sigma_r^2 = J_min / (n - 2) its residual variance. A segment observes the offset when that
sigma is under MAX_SEGMENT_SIGMA_S and no trial offset beyond AMBIGUOUS_SIGMAS of it comes
within AMBIGUOUS_CHI2 of J_min / sigma_r^2 (a second minimum, as on a steady motorway).

**Robustness.** The drive's offset is the median of the observable segments' offsets, so a delay
attack on a minority of the segments does not move it (and a step of the offset mid-drive is
left for the detector to see). Its 1-sigma is the median's standard error from the segments'
spread, sqrt(pi/2) * 1.4826 * MAD / sqrt(n), never less than the segments' combined sigma.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from canspoofd.errors import GpsOffsetError
from canspoofd.model.events import GpsOffset
from canspoofd.model.geo import LocalFrame
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample

FloatArray = npt.NDArray[np.float64]

# The offsets searched, either way: a logger's clock set by hand from a phone is seconds off, not
# minutes; a larger offset is given with --gps-offset.
SEARCH_S = 5.0
GRID_STEP_S = 0.05
# A segment: long enough to hold a few starts, stops or speed changes; short enough that a drive
# of half an hour has a dozen, whose median an attack on a few does not move.
SEGMENT_S = 120.0
MIN_SEGMENTS = 3
# A chord of about a second: over a shorter one the receiver's white noise (0.4 m) is metres per
# second of speed; a longer one averages away the speed changes the lag is seen in.
CHORD_S = 1.0
# A chord longer than this many fix periods spans a gap in the fixes.
MAX_CHORD_PERIODS = 1.5
# The fewest chords a segment's least squares is taken from (two unknowns, tau and s).
MIN_CHORDS = 20
# A segment that does not place the lag to half a second at 1-sigma cannot tell one 1 Hz epoch
# from the next: it does not observe the offset.
MAX_SEGMENT_SIGMA_S = 0.5
# A segment is ambiguous, and observes nothing, where a trial offset further than this many of its
# sigmas from the best fits nearly as well: within AMBIGUOUS_CHI2 (two sigma of one degree of
# freedom) in J / sigma_r^2, the log-likelihood ratio. A steady motorway's cost has such minima.
AMBIGUOUS_SIGMAS = 3.0
AMBIGUOUS_CHI2 = 4.0
# A millisecond, under any logger's stamp resolution: the least a segment's sigma is taken as (a
# noise-free drive would otherwise claim an exact offset).
MIN_SEGMENT_SIGMA_S = 0.001
# The median's standard error per standard deviation, times sqrt(n), for Gaussian spread; and the
# standard deviation per median absolute deviation.
MEDIAN_EFFICIENCY = math.sqrt(math.pi / 2.0)
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True, slots=True)
class SegmentOffset:
    """One segment's estimate: None where it does not observe the offset."""

    start: float
    end: float
    chords: int
    offset_s: float | None
    sigma_s: float | None


@dataclass(frozen=True, slots=True)
class OffsetEstimate:
    """The drive's offset (GPS log time less CAN log time), its 1-sigma and the segments'."""

    offset_s: float
    sigma_s: float
    segments: tuple[SegmentOffset, ...]

    @property
    def used(self) -> tuple[SegmentOffset, ...]:
        return tuple(s for s in self.segments if s.offset_s is not None)

    def event(self, time: float) -> GpsOffset:
        return GpsOffset(
            time=time,
            offset_s=self.offset_s,
            sigma_s=self.sigma_s,
            method="auto",
            samples=sum(s.chords for s in self.used),
        )


def shift_fix(fix: GpsFix, offset_s: float) -> GpsFix:
    """The fix on the CAN log's clock: its time and its receiver UTC moved by -offset_s."""
    if offset_s == 0.0:
        return fix
    utc = None if fix.utc_time is None else fix.utc_time - offset_s
    return replace(fix, time=fix.time - offset_s, utc_time=utc)


def estimate_gps_offset(
    samples: Iterable[CanSample],
    fixes: Sequence[GpsFix],
    *,
    max_can_gap_s: float,
    segment_s: float = SEGMENT_S,
    search_s: float = SEARCH_S,
) -> OffsetEstimate:
    """The constant offset of the fixes' clock against the CAN samples' (see the module's
    docstring). A step longer than ``max_can_gap_s`` between speed samples is a CAN gap: no chord
    within ``search_s`` of one is used. Raises GpsOffsetError when fewer than MIN_SEGMENTS
    segments observe it."""
    speeds = sorted(
        ((s.time, s.speed_mps) for s in samples if isinstance(s, SpeedSample)),
        key=lambda pair: pair[0],
    )
    if len(speeds) < 2 or len(fixes) < 2:
        raise GpsOffsetError(
            f"the GPS offset cannot be estimated: the drive has {len(speeds)} CAN speed samples "
            f"and {len(fixes)} GPS fixes; pass --gps-offset SECONDS (GPS log time less CAN log "
            "time) or check the profile's [can.speed]"
        )
    can_t = np.array([t for t, _ in speeds])
    can_v = np.array([v for _, v in speeds])
    odometer = np.concatenate([[0.0], np.cumsum(0.5 * (can_v[1:] + can_v[:-1]) * np.diff(can_t))])
    start, end, gps_speed = _chords(fixes, can_t, max_can_gap_s, search_s)
    taus = np.arange(-search_s, search_s + GRID_STEP_S / 2.0, GRID_STEP_S)
    segments: list[SegmentOffset] = []
    if len(start):
        count = max(1, round((end[-1] - start[0]) / segment_s))
        edges = np.linspace(start[0], end[-1], count + 1)
        which = np.clip(np.searchsorted(edges, start, side="right") - 1, 0, count - 1)
        for k in range(count):
            mask = which == k
            segments.append(
                _segment(
                    float(edges[k]),
                    float(edges[k + 1]),
                    start[mask],
                    end[mask],
                    gps_speed[mask],
                    can_t,
                    odometer,
                    taus,
                )
            )
    used = [s for s in segments if s.offset_s is not None and s.sigma_s is not None]
    if len(used) < MIN_SEGMENTS:
        raise GpsOffsetError(
            f"the GPS offset cannot be estimated from this drive: of its {len(segments)} "
            f"segments of {segment_s:g} s, {len(used)} change speed enough to place it, and "
            f"{MIN_SEGMENTS} are needed (a longer drive with starts, stops or speed changes); "
            "pass --gps-offset SECONDS (GPS log time less CAN log time)"
        )
    offsets = np.array([s.offset_s for s in used], dtype=float)
    sigmas = np.array([s.sigma_s for s in used], dtype=float)
    median = float(np.median(offsets))
    spread = MAD_TO_SIGMA * float(np.median(np.abs(offsets - median)))
    combined = float(1.0 / math.sqrt(np.sum(1.0 / sigmas**2)))
    sigma = max(MEDIAN_EFFICIENCY * spread / math.sqrt(len(used)), combined)
    return OffsetEstimate(median, sigma, tuple(segments))


def _chords(
    fixes: Sequence[GpsFix], can_t: FloatArray, max_can_gap_s: float, search_s: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The chords' start and end times and GPS speeds: about CHORD_S long, end to end, each across
    no gap in the fixes and with CAN around it, without a gap, for every trial offset."""
    fix_t = np.array([f.time for f in fixes])
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    xy = np.array([frame.to_xy(f.lat_deg, f.lon_deg) for f in fixes])
    steps = np.diff(fix_t)
    positive = steps[steps > 0.0]
    if not len(positive):
        empty = np.empty(0)
        return empty, empty, empty
    period = float(np.median(positive))
    k = max(1, round(CHORD_S / period))
    i = np.arange(0, len(fixes) - k, k)
    j = i + k
    start, end = fix_t[i], fix_t[j]
    duration = end - start
    lo, hi = start - search_s, end + search_s
    # CAN gaps as intervals (gap_start, gap_end), both sorted: those overlapping [lo, hi].
    gap = np.diff(can_t) > max_can_gap_s
    gap_start, gap_end = can_t[:-1][gap], can_t[1:][gap]
    overlapping = np.searchsorted(gap_start, hi, side="left") - np.searchsorted(
        gap_end, lo, side="right"
    )
    ok = (
        (duration > 0.0)
        & (duration <= MAX_CHORD_PERIODS * k * period)
        & (lo >= can_t[0])
        & (hi <= can_t[-1])
        & (overlapping == 0)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.hypot(*(xy[j] - xy[i]).T) / duration
    return start[ok], end[ok], speed[ok]


def _segment(
    seg_start: float,
    seg_end: float,
    start: FloatArray,
    end: FloatArray,
    gps_speed: FloatArray,
    can_t: FloatArray,
    odometer: FloatArray,
    taus: FloatArray,
) -> SegmentOffset:
    """One segment's offset by the grid and parabola of J(tau), or None where it is not seen."""
    n = len(start)
    unseen = SegmentOffset(seg_start, seg_end, n, None, None)
    if n < MIN_CHORDS:
        return unseen
    duration = end - start
    shifted_end = np.interp(end[None, :] - taus[:, None], can_t, odometer)
    shifted_start = np.interp(start[None, :] - taus[:, None], can_t, odometer)
    can_speed = (shifted_end - shifted_start) / duration
    vv = float(gps_speed @ gps_speed)
    vc = can_speed @ gps_speed
    cc = np.einsum("ij,ij->i", can_speed, can_speed)
    cost = vv - np.divide(vc**2, cc, out=np.zeros_like(cc), where=cc > 0.0)
    best = int(np.argmin(cost))
    if best == 0 or best == len(taus) - 1:
        return unseen  # at the search's edge: the minimum may lie beyond it
    before, at, after = cost[best - 1], cost[best], cost[best + 1]
    curvature = (before - 2.0 * at + after) / GRID_STEP_S**2
    if not curvature > 0.0:
        return unseen
    step = 0.5 * GRID_STEP_S * (before - after) / (before - 2.0 * at + after)
    minimum = max(at - 0.25 * (before - after) * step / GRID_STEP_S, 0.0)
    residual_var = minimum / (n - 2)
    sigma = max(math.sqrt(2.0 * residual_var / curvature), MIN_SEGMENT_SIGMA_S)
    offset_s = float(taus[best] + step)
    far = np.abs(taus - offset_s) > AMBIGUOUS_SIGMAS * sigma
    ambiguous = bool(np.any(cost[far] - minimum < AMBIGUOUS_CHI2 * residual_var))
    if not sigma <= MAX_SEGMENT_SIGMA_S or ambiguous:
        return unseen
    return SegmentOffset(seg_start, seg_end, n, offset_s, sigma)
