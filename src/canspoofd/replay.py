"""Replay: a CAN log and an NMEA file through the same Engine as live mode.

Inputs are merged by their own timestamps and fed as fast as the CPU allows;
the same input always gives the same events.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator
from pathlib import Path

from canspoofd.engine import Engine
from canspoofd.events import Event
from canspoofd.sources.logs import BadLine, FrameRecord, SentenceRecord, read_can_log, read_nmea_file

Progress = Callable[[float], None]


def replay(engine: Engine, can_log: str | Path, nmea_file: str | Path, *,
           progress: Progress | None = None, progress_every: int = 200_000) -> Iterator[Event]:
    """Yield every event of the drive, ending with the summary."""
    sentences = read_nmea_file(nmea_file)
    frames = read_can_log(can_log)
    # CAN before NMEA at equal times: the fix is then tested against the freshest pose.
    merged = heapq.merge(((_time(r), 0, r) for r in frames), ((r.time, 1, r) for r in sentences),
                         key=lambda item: (item[0], item[1]))
    started = False
    for n, (time, _, record) in enumerate(merged):
        if not started:
            started = True
            yield from engine.start(time)
        if isinstance(record, FrameRecord):
            yield from engine.feed_frame(record.frame_id, record.data, record.time,
                                         is_error_frame=record.is_error_frame)
        elif isinstance(record, SentenceRecord):
            yield from engine.feed_sentence(record.line)
        else:
            engine.counts["frames"] += 1
            engine.reject("can", "malformed_line", f"line {record.line_no}: {record.text!r}")
        if progress is not None and n % progress_every == 0:
            progress(time)
    yield engine.finish()


def _time(record: FrameRecord | BadLine) -> float:
    return record.time if record.time is not None else float("-inf")
