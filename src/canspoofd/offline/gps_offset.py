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
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.nmea import NmeaParser
from canspoofd.errors import FrameRejected, GpsOffsetError, NmeaRejected
from canspoofd.model.events import GpsOffset
from canspoofd.model.geo import LocalFrame
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample
from canspoofd.sources.logs import FrameRecord, read_can_log, read_nmea_file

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
    _require_data(len(speeds), len(fixes))
    can_t = np.array([t for t, _ in speeds])
    can_v = np.array([v for _, v in speeds])
    odometer = np.concatenate([[0.0], np.cumsum(0.5 * (can_v[1:] + can_v[:-1]) * np.diff(can_t))])
    fix_t = np.array([f.time for f in fixes])
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    xy = np.array([frame.to_xy(f.lat_deg, f.lon_deg) for f in fixes])
    gap = np.diff(can_t) > max_can_gap_s
    chords = _chords(fix_t, xy, can_t[0], can_t[-1], can_t[:-1][gap], can_t[1:][gap], search_s)
    taus = _taus(search_s)
    segments = [
        _segment(lo, hi, *chords.masked(mask), can_t, odometer, taus)
        for lo, hi, mask in _segment_masks(chords, segment_s)
    ]
    return _combine(segments, segment_s)


def estimate_gps_offset_from_logs(
    profile: VehicleProfile,
    can_log: str | Path,
    nmea_file: str | Path,
    *,
    segment_s: float = SEGMENT_S,
    search_s: float = SEARCH_S,
) -> OffsetEstimate:
    """``estimate_gps_offset`` of a recorded drive's files, the same figures in bounded memory.

    The NMEA file is read once, keeping each fix's time and local x, y (24 bytes a fix). The CAN
    log is read twice: once for the speed samples' span and gaps, then for the odometer, kept only
    over the segment in hand plus ``search_s`` either side (``_OdometerWindow``). A log whose
    speed samples go back in time is estimated by ``estimate_gps_offset`` on the whole drive,
    which sorts them first."""
    max_can_gap_s = profile.reconstruction.max_can_gap_s
    span = _SpeedSpan(max_can_gap_s)
    for t, _ in _speed_samples(profile, can_log):
        if not span.add(t):
            from canspoofd.offline.replay import load_drive  # replay imports this module

            drive = load_drive(profile, can_log, nmea_file)
            return estimate_gps_offset(
                drive.samples,
                drive.fixes,
                max_can_gap_s=max_can_gap_s,
                segment_s=segment_s,
                search_s=search_s,
            )
    fix_t, x, y = array("d"), array("d"), array("d")
    frame: LocalFrame | None = None
    parser = NmeaParser()
    for record in read_nmea_file(nmea_file):
        try:
            fix = parser.feed(record.line)
        except NmeaRejected:
            continue
        if fix is None:
            continue
        if frame is None:
            frame = LocalFrame(fix.lat_deg, fix.lon_deg)
        fix_x, fix_y = frame.to_xy(fix.lat_deg, fix.lon_deg)
        fix_t.append(fix.time)
        x.append(fix_x)
        y.append(fix_y)
    _require_data(span.count, len(fix_t))
    xy = np.column_stack([np.frombuffer(x), np.frombuffer(y)])
    gap_start, gap_end = np.array(span.gap_start), np.array(span.gap_end)
    chords = _chords(np.frombuffer(fix_t), xy, span.first, span.last, gap_start, gap_end, search_s)
    taus = _taus(search_s)
    # Each segment's chords by index, not by a mask over all of them: a 10 h drive has 300
    # segments of 36,000 chords.
    layout = [(lo, hi, np.flatnonzero(mask)) for lo, hi, mask in _segment_masks(chords, segment_s)]
    # Each segment's CAN: its chords' ends, every trial offset away; None: too few chords to test.
    needs = [
        (float(chords.start[i].min()) - search_s, float(chords.end[i].max()) + search_s)
        if len(i) >= MIN_CHORDS
        else None
        for _, _, i in layout
    ]
    segments: list[SegmentOffset] = []
    window = _OdometerWindow()

    def conclude_ready(final: bool) -> None:
        while len(segments) < len(layout):
            k = len(segments)
            need = needs[k]
            lo, hi, mask = layout[k]
            if need is None:
                none = np.empty(0)  # too few chords: _segment returns before it looks at CAN
                segments.append(_segment(lo, hi, *chords.masked(mask), none, none, taus))
                continue
            if not final and window.last_t < need[1]:
                return
            can_t, odometer = window.arrays()
            segments.append(_segment(lo, hi, *chords.masked(mask), can_t, odometer, taus))
            later = [n[0] for n in needs[k + 1 :] if n is not None]
            if later:
                window.drop_before(min(later))

    for t, v in _speed_samples(profile, can_log):
        if window.add(t, v):
            conclude_ready(final=False)
    window.flush()
    conclude_ready(final=True)
    return _combine(segments, segment_s)


def _speed_samples(profile: VehicleProfile, can_log: str | Path) -> Iterator[tuple[float, float]]:
    """The CAN log's speed samples as (time, speed_mps), in file order."""
    decoder = FrameDecoder(profile)
    for record in read_can_log(can_log, keep=decoder.knows):
        if not isinstance(record, FrameRecord):
            continue
        try:
            sample = decoder.decode(
                record.frame_id, record.data, record.time, is_extended=record.is_extended
            )
        except FrameRejected:
            continue
        if isinstance(sample, SpeedSample):
            yield sample.time, sample.speed_mps


class _SpeedSpan:
    """The speed samples' first and last time and their gaps, seen one at a time."""

    def __init__(self, max_can_gap_s: float) -> None:
        self.max_can_gap_s = max_can_gap_s
        self.count = 0
        self.first = self.last = math.nan
        self.gap_start: list[float] = []
        self.gap_end: list[float] = []

    def add(self, t: float) -> bool:
        """Take a sample's time; False if it is earlier than the one before."""
        if self.count:
            if t < self.last:
                return False
            if t - self.last > self.max_can_gap_s:
                self.gap_start.append(self.last)
                self.gap_end.append(t)
        else:
            self.first = t
        self.count += 1
        self.last = t
        return True


class _OdometerWindow:
    """The integral of the CAN speed over a sliding stretch of the log, in chunks.

    ``D_n = D_(n-1) + (v_(n-1) + v_n) / 2 * (t_n - t_(n-1))``, summed in the order
    ``estimate_gps_offset``'s cumsum takes, so each value is the one it has for the whole log.
    """

    CHUNK = 4096

    def __init__(self) -> None:
        self._t: list[float] = []
        self._v: list[float] = []
        self._chunks: list[tuple[FloatArray, FloatArray]] = []
        self._prev: tuple[float, float, float] | None = None  # the last flushed (t, v, D)
        self.last_t = -math.inf

    def add(self, t: float, v: float) -> bool:
        """Take a sample; True when a chunk was completed (the window moved on)."""
        self._t.append(t)
        self._v.append(v)
        if len(self._t) < self.CHUNK:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        if not self._t:
            return
        t, v = np.array(self._t), np.array(self._v)
        self._t, self._v = [], []
        if self._prev is None:
            odometer = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        else:
            t0, v0, d0 = self._prev
            tt, vv = np.concatenate([[t0], t]), np.concatenate([[v0], v])
            steps = 0.5 * (vv[1:] + vv[:-1]) * np.diff(tt)
            odometer = np.cumsum(np.concatenate([[d0], steps]))[1:]
        self._prev = (float(t[-1]), float(v[-1]), float(odometer[-1]))
        self._chunks.append((t, odometer))
        self.last_t = float(t[-1])

    def arrays(self) -> tuple[FloatArray, FloatArray]:
        return (
            np.concatenate([c[0] for c in self._chunks]),
            np.concatenate([c[1] for c in self._chunks]),
        )

    def drop_before(self, time: float) -> None:
        """Forget the chunks no interpolation at ``time`` or later needs (the sample at or before
        ``time`` is kept, one end of its interval)."""
        while len(self._chunks) > 1 and self._chunks[1][0][0] <= time:
            self._chunks.pop(0)


def _require_data(speeds: int, fixes: int) -> None:
    if speeds < 2 or fixes < 2:
        raise GpsOffsetError(
            f"the GPS offset cannot be estimated: the drive has {speeds} CAN speed samples "
            f"and {fixes} GPS fixes; pass --gps-offset SECONDS (GPS log time less CAN log "
            "time) or check the profile's [can.speed]"
        )


def _taus(search_s: float) -> FloatArray:
    return np.arange(-search_s, search_s + GRID_STEP_S / 2.0, GRID_STEP_S)


@dataclass(frozen=True, slots=True)
class _Chords:
    start: FloatArray
    end: FloatArray
    gps_speed: FloatArray

    def masked(
        self, which: npt.NDArray[np.bool_] | npt.NDArray[np.intp]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The chords a mask, or sorted indices, pick (the same ones, in the same order)."""
        return self.start[which], self.end[which], self.gps_speed[which]


def _segment_masks(
    chords: _Chords, segment_s: float
) -> Iterator[tuple[float, float, npt.NDArray[np.bool_]]]:
    """Each segment's span and which chords start in it."""
    start, end = chords.start, chords.end
    if not len(start):
        return
    count = max(1, round((end[-1] - start[0]) / segment_s))
    edges = np.linspace(start[0], end[-1], count + 1)
    which = np.clip(np.searchsorted(edges, start, side="right") - 1, 0, count - 1)
    for k in range(count):
        yield float(edges[k]), float(edges[k + 1]), which == k


def _combine(segments: list[SegmentOffset], segment_s: float) -> OffsetEstimate:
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
    fix_t: FloatArray,
    xy: FloatArray,
    can_first: float,
    can_last: float,
    gap_start: FloatArray,
    gap_end: FloatArray,
    search_s: float,
) -> _Chords:
    """The chords' start and end times and GPS speeds: about CHORD_S long, end to end, each across
    no gap in the fixes and with CAN around it, without a gap (``gap_start``, ``gap_end``: the
    speed samples either side of each), for every trial offset."""
    steps = np.diff(fix_t)
    positive = steps[steps > 0.0]
    if not len(positive):
        empty = np.empty(0)
        return _Chords(empty, empty, empty)
    period = float(np.median(positive))
    k = max(1, round(CHORD_S / period))
    i = np.arange(0, len(fix_t) - k, k)
    j = i + k
    start, end = fix_t[i], fix_t[j]
    duration = end - start
    lo, hi = start - search_s, end + search_s
    # CAN gaps overlapping [lo, hi] (both ends sorted).
    overlapping = np.searchsorted(gap_start, hi, side="left") - np.searchsorted(
        gap_end, lo, side="right"
    )
    ok = (
        (duration > 0.0)
        & (duration <= MAX_CHORD_PERIODS * k * period)
        & (lo >= can_first)
        & (hi <= can_last)
        & (overlapping == 0)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.hypot(*(xy[j] - xy[i]).T) / duration
    return _Chords(start[ok], end[ok], speed[ok])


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
