"""Offline inputs: candump logs and NMEA files, as timestamped records.

Both readers are tolerant: a malformed line becomes a counted rejection, never
an exception, so one bad line in a 10-hour log does not end a replay.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import can

from canspoofd.errors import SourceError
from canspoofd.nmea import utc_seconds

# linux/can.h: the flag bit of an error frame's ID, and the 11- and 29-bit ID masks.
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
# A forward step of a log's clock longer than this must be confirmed by the next frame. It is the
# profile's default max_can_gap_s: a shorter step is ordinary sampling to the integrator, a longer one
# a gap or an outage, which one line alone must not cause. A forged stamp below it costs at most this
# long of frames (dropped as can_time_backwards); a real gap of any length is honoured.
MAX_UNCONFIRMED_JUMP_S = 0.5


@dataclass(frozen=True, slots=True)
class FrameRecord:
    time: float
    frame_id: int
    data: bytes
    is_error_frame: bool = False
    is_extended: bool = False  # a 29-bit ID; an error frame's ID is its error class, never extended


@dataclass(frozen=True, slots=True)
class BadLine:
    """A line that could not be read; ``source`` is 'can' or 'nmea'."""

    time: float | None
    source: str
    line_no: int
    text: str
    # The counter it goes to, after the source: can_malformed_line. CAN lines also have
    # time_invalid (a stamp that is not a finite time at or after 0) and time_jump (a step forward
    # past MAX_UNCONFIRMED_JUMP_S that the next frame does not confirm).
    reason: str = "malformed_line"


@dataclass(frozen=True, slots=True)
class SentenceRecord:
    time: float
    line: str


# candump -L (can-utils lib.c sprint_canframe): an 11-bit ID as 3 hex digits, a 29-bit ID or an
# error frame's class as 8. The sign is let in so that a negative stamp is time_invalid, not malformed.
_CANDUMP = re.compile(r"^\((-?\d+(?:\.\d+)?)\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|[0-9A-Fa-f]*)"
                      r"(?:\s+[RT])?$")

# A record before its clock is checked: (line number, text for a BadLine, record).
_Numbered = tuple[int, str, "FrameRecord | BadLine"]


def read_candump(path: Path) -> Iterator[FrameRecord | BadLine]:
    """candump -L lines: ``(time) iface ID#DATA``. CAN FD (``##``) is reported as malformed.

    One record per non-empty line, in file order; see ``_checked_clock`` for the stamps.
    """
    try:
        handle = path.open("r", errors="replace")
    except OSError as exc:
        raise SourceError(f"cannot open CAN log {path}: {exc.strerror}") from None
    with handle:
        yield from _checked_clock((line_no, line.strip()[:80], _parse_candump(line.strip(), line_no))
                                  for line_no, line in enumerate(handle, 1) if line.strip())


def _parse_candump(text: str, line_no: int) -> FrameRecord | BadLine:
    match = _CANDUMP.match(text)
    if match is None:
        return BadLine(None, "can", line_no, text[:80])
    stamp, _, id_text, payload = match.groups()
    if not payload.startswith("R") and len(payload) % 2:
        return BadLine(None, "can", line_no, text[:80])
    data = b"" if payload.startswith("R") else bytes.fromhex(payload)
    can_id = int(id_text, 16)
    eight_digits = len(id_text) == 8
    is_error_frame = eight_digits and bool(can_id & CAN_ERR_FLAG)
    # Bits candump never prints: above 11 bits in a standard ID, the EFF/RTR flags in an 8-digit one.
    if len(data) > 8 or can_id > (CAN_ERR_FLAG | CAN_EFF_MASK if eight_digits else CAN_SFF_MASK):
        return BadLine(None, "can", line_no, text[:80])
    return FrameRecord(float(stamp), can_id & CAN_EFF_MASK, data, is_error_frame,
                       is_extended=eight_digits and not is_error_frame)


def _checked_clock(records: Iterable[_Numbered]) -> Iterator[FrameRecord | BadLine]:
    """Frames whose stamps one hostile line cannot push off the log's clock; one record per input.

    A stamp that is not finite or is negative is ``time_invalid`` (0 is kept: relative logs start
    there). A frame more than MAX_UNCONFIRMED_JUMP_S after the running time waits for the next
    frame: if that one is not earlier than the jump's own stamp minus the bound, the jump is real
    (a logger restart, a quiet bus) and is honoured, otherwise it is ``time_jump`` and the running
    time stays. The first frame is judged the same way against the second. A stamp before the
    running time is passed on for the engine to drop, and the running time stays: one
    ``can_time_backwards``. A BadLine takes the running time (None before any frame), so that a
    merge by time places it beside its neighbours.
    """
    running: float | None = None
    pending: tuple[int, str, FrameRecord] | None = None  # a jump, waiting for the next frame
    held: list[BadLine] = []  # lines after the pending jump
    for line_no, text, record in records:
        if isinstance(record, FrameRecord) and not (math.isfinite(record.time) and record.time >= 0.0):
            record = BadLine(None, "can", line_no, text, "time_invalid")
        if isinstance(record, BadLine):
            if pending is None:
                yield replace(record, time=running)
            else:
                held.append(record)
            continue
        if pending is not None:
            jump_line, jump_text, jump = pending
            if record.time > jump.time - MAX_UNCONFIRMED_JUMP_S:
                running = jump.time
                yield jump
            else:
                yield BadLine(running, "can", jump_line, jump_text, "time_jump")
            yield from (replace(bad, time=running) for bad in held)
            pending, held = None, []
        if running is None or record.time - running > MAX_UNCONFIRMED_JUMP_S:
            pending = (line_no, text, record)
            continue
        running = max(running, record.time)
        yield record
    if pending is not None:
        jump_line, jump_text, jump = pending
        if running is None:  # the only frame: nothing contradicts it
            running = jump.time
            yield jump
        else:
            yield BadLine(running, "can", jump_line, jump_text, "time_jump")
        yield from (replace(bad, time=running) for bad in held)


def read_can_log(path: str | Path) -> Iterator[FrameRecord | BadLine]:
    """Any log python-can reads (.asc, .blf, .trc, ...); candump .log/.candump through our own reader."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"CAN log {path} does not exist")
    if path.suffix in (".log", ".candump", ".txt"):
        return read_candump(path)
    return _read_python_can(path)


def _read_python_can(path: Path) -> Iterator[FrameRecord | BadLine]:
    """A python-can log through the same clock checks; ``line_no`` is the message's number."""
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise SourceError(f"cannot read CAN log {path}: {exc}") from None
    with reader:
        yield from _checked_clock(_numbered_messages(reader))


def _numbered_messages(messages: Iterable[can.Message]) -> Iterator[_Numbered]:
    for n, msg in enumerate(messages, 1):
        data = bytes(msg.data or b"")
        record = FrameRecord(float(msg.timestamp), msg.arbitration_id, data, msg.is_error_frame,
                             is_extended=msg.is_extended_id and not msg.is_error_frame)
        yield n, f"{msg.arbitration_id:X}#{data.hex().upper()}", record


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
