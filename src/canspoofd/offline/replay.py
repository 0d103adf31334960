"""Replay: a CAN log and an NMEA file through the same Engine as live mode.

Inputs are merged by their own timestamps and fed as fast as the CPU allows;
the same input always gives the same events. A GPS log stamped by another clock than the CAN
log's has its fixes moved onto the CAN clock by a given offset (``offline.gps_offset``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.core.nmea import NmeaParser
from canspoofd.errors import FrameRejected, NmeaRejected
from canspoofd.model.events import Event, GpsOffset
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix
from canspoofd.offline.gps_offset import shift_fix
from canspoofd.sources.logs import (
    BadLine,
    FrameRecord,
    SentenceRecord,
    SetAside,
    read_can_log,
    read_nmea_file,
)

Progress = Callable[[float], None]


def replay(
    engine: Engine,
    can_log: str | Path,
    nmea_file: str | Path,
    *,
    progress: Progress | None = None,
    progress_every: int = 200_000,
    gps_offset: GpsOffset | None = None,
) -> Iterator[Event]:
    """Yield every event of the drive, ending with the summary.

    With ``gps_offset``, every fix is moved by its -``offset_s`` (``shift_fix``) and the event
    goes out right after ``started``, its time the drive's start.
    """
    offset_s = gps_offset.offset_s if gps_offset is not None else 0.0
    if offset_s:
        # The engine makes its fixes with its parser; this one makes them on the CAN clock.
        engine.parser = ShiftedParser(offset_s)
    sentences = read_nmea_file(nmea_file)
    # The frames no decoder takes are counted by the reader, not handed over one by one.
    decoder = engine.decoder
    frames = read_can_log(can_log, keep=None if decoder is None else decoder.knows)
    started = False
    for n, (time, record) in enumerate(_merged(frames, sentences, offset_s)):
        # The drive starts at the first input with a time of its own; lines without one (garbage
        # before the first frame, an NMEA file with no time in it) sort first and say nothing.
        if not started and _has_time(record):
            started = True
            yield from _start(engine, time, gps_offset)
        if isinstance(record, FrameRecord):
            yield from engine.feed_frame(
                record.frame_id,
                record.data,
                record.time,
                is_error_frame=record.is_error_frame,
                is_extended=record.is_extended,
            )
        elif isinstance(record, SentenceRecord):
            yield from engine.feed_sentence(record.line)
        elif isinstance(record, SetAside):
            engine.feed_unknown_frames(
                record.count, "unknown_id: an ID the profile does not decode"
            )
        else:
            engine.feed_bad_line(
                record.source, record.reason, f"line {record.line_no}: {record.text!r}"
            )
        if progress is not None and n % progress_every == 0:
            progress(time)
    summary = engine.finish()
    if not started:
        yield from _start(engine, summary.time, gps_offset)
    yield summary


def _merged(
    frames: Iterable[FrameRecord | BadLine | SetAside],
    sentences: Iterable[SentenceRecord],
    offset_s: float,
) -> Iterator[tuple[float, FrameRecord | SentenceRecord | BadLine | SetAside]]:
    """Both logs by time, each in its own order: ``heapq.merge`` of the two on (time, stream).

    CAN before NMEA at equal times: the fix is then tested against the freshest pose. A line
    without a time sorts first (-inf). Written out for two streams, whose heads alone decide:
    a CAN log is mostly frames between two sentences.
    """
    pending = iter(sentences)
    sentence = next(pending, None)
    sentence_time = math.inf if sentence is None else sentence.time - offset_s
    for record in frames:
        time = record.time if record.time is not None else -math.inf
        while sentence is not None and sentence_time < time:
            yield sentence_time, sentence
            sentence = next(pending, None)
            sentence_time = math.inf if sentence is None else sentence.time - offset_s
        yield time, record
    while sentence is not None:
        yield sentence_time, sentence
        sentence = next(pending, None)
        sentence_time = math.inf if sentence is None else sentence.time - offset_s


def _start(engine: Engine, time: float, gps_offset: GpsOffset | None) -> list[Event]:
    offset = [] if gps_offset is None else [replace(gps_offset, time=time)]
    return [*engine.start(time), *offset]


class ShiftedParser(NmeaParser):
    """The NMEA parser whose fixes are on the CAN log's clock: moved by -``offset_s``."""

    def __init__(self, offset_s: float) -> None:
        super().__init__()
        self.offset_s = offset_s

    def feed(self, line: str, received: float | None = None) -> GpsFix | None:
        fix = super().feed(line, received)
        return None if fix is None else shift_fix(fix, self.offset_s)


@dataclass(frozen=True, slots=True)
class Drive:
    """A recorded drive decoded once: for calibration and evaluation sweeps."""

    samples: list[CanSample]
    fixes: list[GpsFix]
    frames: int  # frames read; a line that is not a frame is counted in ``rejected`` only
    rejected: dict[str, int]

    def with_gps_offset(self, offset_s: float) -> Drive:
        """The drive with its fixes on the CAN log's clock: moved by -``offset_s``."""
        return replace(self, fixes=[shift_fix(f, offset_s) for f in self.fixes])

    def between(self, start: float, end: float) -> Drive:
        """The part of the drive from ``start`` to before ``end`` (for out-of-sample checks)."""
        return replace(
            self,
            samples=[s for s in self.samples if start <= s.time < end],
            fixes=[f for f in self.fixes if start <= f.time < end],
        )


def load_drive(profile: VehicleProfile, can_log: str | Path, nmea_file: str | Path) -> Drive:
    """Decode a drive's CAN log and NMEA file into time-ordered samples and fixes."""
    decoder = FrameDecoder(profile)
    return decode_drive(
        profile,
        read_can_log(can_log, keep=decoder.knows),
        (sentence.line for sentence in read_nmea_file(nmea_file)),
        decoder=decoder,
    )


def decode_drive(
    profile: VehicleProfile,
    frames: Iterable[FrameRecord | BadLine | SetAside],
    sentences: Iterable[str],
    *,
    decoder: FrameDecoder | None = None,
) -> Drive:
    """Decode frame records and NMEA lines (from files, or made in memory) into a Drive.

    Samples are sorted by time (stable: equal times keep their order); fixes keep the order of
    the sentences. Every rejection is counted in ``Drive.rejected`` under its counter's name.
    """
    decoder = decoder or FrameDecoder(profile)
    parser = NmeaParser()
    rejected: Counter[str] = Counter()
    samples: list[CanSample] = []
    count = 0
    for record in frames:
        if isinstance(record, BadLine):
            rejected[f"{record.source}_{record.reason}"] += 1
            continue
        if isinstance(record, SetAside):
            count += record.count
            rejected["can_unknown_id"] += record.count
            continue
        count += 1
        try:
            samples.append(
                decoder.decode(
                    record.frame_id, record.data, record.time, is_extended=record.is_extended
                )
            )
        except FrameRejected as exc:
            rejected[f"can_{exc.reason}"] += 1
    fixes: list[GpsFix] = []
    for line in sentences:
        try:
            fix = parser.feed(line)
        except NmeaRejected as exc:
            rejected[f"nmea_{exc.reason}"] += 1
            continue
        if fix is not None:
            fixes.append(fix)
    samples.sort(key=lambda s: s.time)
    return Drive(samples, fixes, count, dict(rejected))


def replay_drive(engine: Engine, drive: Drive) -> list[Event]:
    """Replay already decoded samples and fixes (same ordering rule as ``replay``)."""
    # By time; at one time a sample before a fix: heapq.merge(samples, fixes) by time, written
    # out as _merged is and inline, with no generator or type test per item (the calibration's
    # searches replay a drive a hundred times).
    feed_sample, feed_fix = engine.feed_sample, engine.feed_fix
    events: list[Event] = []
    fixes = iter(drive.fixes)
    fix = next(fixes, None)
    for sample in drive.samples:
        while fix is not None and fix.time < sample.time:
            events.extend(feed_fix(fix))
            fix = next(fixes, None)
        events.extend(feed_sample(sample))
    while fix is not None:
        events.extend(feed_fix(fix))
        fix = next(fixes, None)
    return events


def _has_time(record: FrameRecord | SentenceRecord | BadLine | SetAside) -> bool:
    if isinstance(record, SentenceRecord):
        return record.timed
    return record.time is not None
