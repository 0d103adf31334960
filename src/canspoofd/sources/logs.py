"""Offline inputs: candump logs and NMEA files, as timestamped records.

Both readers are tolerant: a malformed line becomes a counted rejection, never
an exception, so one bad line in a 10-hour log does not end a replay.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can

from canspoofd.errors import SourceError
from canspoofd.nmea import utc_seconds

CAN_ERR_FLAG = 0x20000000


@dataclass(frozen=True, slots=True)
class FrameRecord:
    time: float
    frame_id: int
    data: bytes
    is_error_frame: bool = False
    is_extended: bool = False


@dataclass(frozen=True, slots=True)
class BadLine:
    """A line that could not be read; ``source`` is 'can' or 'nmea'."""

    time: float | None
    source: str
    line_no: int
    text: str
    reason: str = "malformed_line"  # the counter it goes to, after the source: can_malformed_line


@dataclass(frozen=True, slots=True)
class SentenceRecord:
    time: float
    line: str


_CANDUMP = re.compile(r"^\((\d+(?:\.\d+)?)\)\s+(\S+)\s+([0-9A-Fa-f]{1,8})#(R\d?|[0-9A-Fa-f]*)(?:\s+[RT])?$")


def read_candump(path: Path) -> Iterator[FrameRecord | BadLine]:
    """candump -L lines: ``(time) iface ID#DATA``. CAN FD (``##``) is reported as malformed."""
    try:
        handle = path.open("r", errors="replace")
    except OSError as exc:
        raise SourceError(f"cannot open CAN log {path}: {exc.strerror}") from None
    last_time: float | None = None
    with handle:
        for line_no, line in enumerate(handle, 1):
            text = line.strip()
            if not text:
                continue
            match = _CANDUMP.match(text)
            if match is None or (not match.group(4).startswith("R") and len(match.group(4)) % 2):
                yield BadLine(last_time, "can", line_no, text[:80])
                continue
            last_time = float(match.group(1))
            can_id = int(match.group(3), 16)
            payload = match.group(4)
            data = b"" if payload.startswith("R") else bytes.fromhex(payload)
            if len(data) > 8:
                yield BadLine(last_time, "can", line_no, text[:80])
                continue
            yield FrameRecord(last_time, can_id & 0x1FFFFFFF, data, bool(can_id & CAN_ERR_FLAG))


def read_can_log(path: str | Path) -> Iterator[FrameRecord | BadLine]:
    """Any log python-can reads (.asc, .blf, .trc, ...); candump .log/.candump through our own reader."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"CAN log {path} does not exist")
    if path.suffix in (".log", ".candump", ".txt"):
        return read_candump(path)
    return _read_python_can(path)


def _read_python_can(path: Path) -> Iterator[FrameRecord | BadLine]:
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise SourceError(f"cannot read CAN log {path}: {exc}") from None
    with reader:
        for msg in reader:
            yield FrameRecord(msg.timestamp, msg.arbitration_id, bytes(msg.data or b""), msg.is_error_frame)


_TIME_FIELD = re.compile(r"^\$..(RMC|GGA|GLL|ZDA|GNS),(\d{6}(?:\.\d+)?),")
_RMC_DATE = re.compile(r"^\$..RMC,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,(\d{6}),")


def read_nmea_file(path: str | Path) -> list[SentenceRecord]:
    """NMEA lines stamped with the receiver's own UTC, for merging with a CAN log.

    NMEA carries only the time of day in most sentences and the date in RMC, so
    each line takes the date of the nearest RMC; a line without a time field
    takes the time of the line before it. Lines are returned in file order.
    """
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except FileNotFoundError:
        raise SourceError(f"NMEA file {path} does not exist") from None
    except OSError as exc:
        raise SourceError(f"cannot read NMEA file {path}: {exc.strerror}") from None
    date = next((d for d in (_rmc_date(line) for line in lines) if d), None)
    records: list[SentenceRecord] = []
    last_time = 0.0
    last_tod: float | None = None
    for line in lines:
        if not line.strip():
            continue
        date = _rmc_date(line) or date
        match = _TIME_FIELD.match(line.strip())
        if match and date is not None:
            try:
                hh, mm, ss = int(match.group(2)[:2]), int(match.group(2)[2:4]), float(match.group(2)[4:])
                tod = hh * 3600 + mm * 60 + ss
                if last_tod is not None and tod < last_tod - 43200:
                    date += dt.timedelta(days=1)  # midnight rollover before the next RMC says so
                last_tod = tod
                whole = int(ss)
                last_time = utc_seconds(date, dt.time(hh, mm, whole, int(round((ss - whole) * 1e6)) % 1000000))
            except ValueError:
                pass  # the parser will reject this line; keep the previous time for ordering
        records.append(SentenceRecord(last_time, line))
    return records


def _rmc_date(line: str) -> dt.date | None:
    match = _RMC_DATE.match(line.strip())
    if not match:
        return None
    d = match.group(1)
    try:
        return dt.date(2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]))
    except ValueError:
        return None
