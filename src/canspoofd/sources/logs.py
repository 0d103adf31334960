"""Offline inputs: candump logs and NMEA files, as timestamped records.

Both readers are tolerant: a malformed line becomes a counted rejection, never
an exception, so one bad line in a 10-hour log does not end a replay.
"""

from __future__ import annotations

import datetime as dt
import gzip
import math
import re
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO, cast

import can

from canspoofd.core.nmea import (
    MAX_UNCONFIRMED_TIME_JUMP_S,
    DayClock,
    TimeOfDay,
    parse_ddmmyy,
    parse_time_of_day,
    parse_zda_date,
)
from canspoofd.errors import NmeaRejected, SourceError

# linux/can.h: the flag bit of an error frame's ID, and the 11- and 29-bit ID masks.
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
# A forward step of a log's clock longer than this must be confirmed by the next frame. It is the
# profile's default max_can_gap_s: a shorter step is ordinary sampling to the integrator, a longer
# one a gap or an outage, which one line alone must not cause. A forged stamp below it costs at most
# this long of frames (dropped as can_time_backwards); a real gap of any length is honoured.
MAX_UNCONFIRMED_JUMP_S = 0.5
# How many bad lines may wait behind an undecided jump before it is decided unconfirmed: a bound on
# the memory one line costs (a jump followed by a gigabyte of garbage).
CAN_LOOKAHEAD_LINES = 256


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
class SetAside:
    """``count`` consecutive frames the reader's ``keep`` refused: IDs nobody decodes, each past
    the clock checks as a FrameRecord would be; ``time`` is the first one's stamp. Most of a bus:
    replay counts them as ``unknown_id`` without a record each."""

    time: float
    count: int


@dataclass(frozen=True, slots=True)
class SentenceRecord:
    """One NMEA line and the receiver's UTC it is ordered by.

    ``timed`` is False when no line of the file carried a time the reader accepted (garbage, or a
    GGA-only file with no date): ``time`` is then 0.0, which says nothing of when the line was.
    """

    time: float
    line: str
    timed: bool = True


# candump -L (can-utils lib.c sprint_canframe): an 11-bit ID as 3 hex digits, a 29-bit ID or an
# error frame's class as 8. The sign is let in so that a negative stamp is time_invalid, not
# malformed.
_CANDUMP = re.compile(
    r"^\((-?\d+(?:\.\d+)?)\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|[0-9A-Fa-f]*)"
    r"(?:\s+[RT])?$"
)

# _numbered_lines remembers for this many ID texts whether their data frames are refused (a bus
# has a hundred).
REFUSED_IDS_KEPT = 4096

# A record before its clock is checked: (line number, text for a BadLine, record).
# A data frame the reader's ``keep`` refused, parsed only as far as its checks and its stamp:
# (stamp, the whole line). Off the clock's common path it is parsed in full after all.
_Refused = tuple[float, str]
_Numbered = tuple[int, str, FrameRecord | BadLine | _Refused]


class _Clock:
    """The running time ``_checked_clock`` keeps, and its run of refused frames not yet handed
    over: shared with ``_numbered_lines``, which counts a refused frame on the common path itself
    rather than hand it over, as ``_checked_clock`` would have counted it."""

    __slots__ = ("aside", "aside_time", "pending", "running")

    def __init__(self) -> None:
        self.running: float | None = None
        self.pending: tuple[int, str, FrameRecord] | None = None  # a jump, waiting for the next
        self.aside, self.aside_time = 0, 0.0

    def set_aside(self, time: float) -> None:
        """One more refused frame on the common path, stamped ``time`` (after the running time
        has moved to it)."""
        if not self.aside:
            self.aside_time = time
        self.aside += 1


def open_text_log(path: Path) -> TextIO:
    """A log file as text; gzip'd when its name ends in ``.gz``, as fleet loggers store them."""
    if path.suffix == ".gz":
        return gzip.open(path, "rt", errors="replace")
    return path.open("r", errors="replace")


# Whether a reader hands over a data frame of this ID and ID format (29-bit) as a record.
Keep = Callable[[int, bool], bool]


def read_candump(
    path: Path, keep: Keep | None = None
) -> Iterator[FrameRecord | BadLine | SetAside]:
    """candump -L lines: ``(time) iface ID#DATA``. CAN FD (``##``) is reported as malformed.

    One record per non-empty line, in file order; see ``_checked_clock`` for the stamps. A
    compressed log cut short (a logger that lost power) ends with one ``truncated`` line. With
    ``keep``, runs of data frames it refuses come as one SetAside each.
    """
    try:
        handle = open_text_log(path)
    except OSError as exc:
        raise SourceError(f"cannot open CAN log {path}: {exc.strerror}") from None
    with handle:
        clock = _Clock()
        yield from _checked_clock(_numbered_lines(handle, keep, clock), keep, clock)


# How far into each end of a log ``candump_span`` looks for a stamped line.
SPAN_PEEK_BYTES = 4096


def candump_span(path: str | Path) -> tuple[float, float] | None:
    """The stamps of the first and last frames of an uncompressed candump -L log, read from its
    two ends only; None for a compressed log (no end to seek to), another format, or ends without
    a frame. A progress estimate: the clock checks of ``read_candump`` are not applied."""
    path = Path(path)
    if path.suffix not in (".log", ".candump", ".txt"):
        return None
    try:
        with path.open("rb") as handle:
            head = handle.read(SPAN_PEEK_BYTES)
            handle.seek(max(0, handle.seek(0, 2) - SPAN_PEEK_BYTES))
            tail = handle.read()
    except OSError:
        return None

    def stamps(chunk: bytes) -> list[float]:
        lines = chunk.decode("ascii", errors="replace").splitlines()
        records = (_parse_candump(line.strip(), 0) for line in lines)
        return [r.time for r in records if isinstance(r, FrameRecord) and math.isfinite(r.time)]

    first, last = stamps(head), stamps(tail)
    return (first[0], last[-1]) if first and last and last[-1] >= first[0] else None


def _numbered_lines(
    lines: Iterable[str], keep: Keep | None = None, clock: _Clock | None = None
) -> Iterator[_Numbered]:
    """Each non-empty line parsed. With ``clock`` (``_checked_clock``'s), a data frame ``keep``
    refuses whose stamp is on the clock's common path is counted into it instead: the same checks
    as ``_parse_candump``'s and the clock's, without a record or a generator step (most of a
    bus)."""
    line_no = 0
    match = _CANDUMP.match
    refused_ids: dict[str, bool] = {}  # an ID's text: whether its data frames are refused
    fast = keep is not None and clock is not None
    c = clock if clock is not None else _Clock()
    kept: Keep = keep if keep is not None else lambda _id, _extended: True
    # The clock's books in locals between two records: _checked_clock reads and writes them only
    # while this generator waits at its yield.
    running, aside, aside_time = c.running, c.aside, c.aside_time
    try:
        for line_no, line in enumerate(lines, 1):
            text = line.strip()
            if not text:
                continue
            found = match(text)
            if fast and found is not None and running is not None and c.pending is None:
                stamp, _, id_text, payload = found.groups()
                refused = refused_ids.get(id_text)
                if refused is None:
                    if len(refused_ids) >= REFUSED_IDS_KEPT:  # a hostile log's every ID
                        refused_ids.clear()
                    refused = refused_ids[id_text] = _refused_id(id_text, kept)
                # What _parse_candump and the clock check would pass: a stamp at or after 0 (digits,
                # so finite), an even number of hex digits up to 16 or a remote request, no jump.
                if (
                    refused
                    and stamp[0] != "-"
                    and len(payload) <= 16
                    and (not len(payload) % 2 or payload[:1] == "R")
                    and (time := float(stamp)) - running <= MAX_UNCONFIRMED_JUMP_S
                ):
                    if time > running:
                        running = time
                    if not aside:
                        aside_time = time
                    aside += 1
                    continue
            c.running, c.aside, c.aside_time = running, aside, aside_time
            yield line_no, text[:80], _parse_candump(text, line_no, keep, found)
            running, aside, aside_time = c.running, c.aside, c.aside_time
        c.running, c.aside, c.aside_time = running, aside, aside_time
    except (OSError, EOFError) as exc:  # gzip: a bad or cut-short stream, found as it is read
        c.running, c.aside, c.aside_time = running, aside, aside_time
        text = f"compressed log ends early: {exc}"[:80]
        yield line_no + 1, text, BadLine(None, "can", line_no + 1, text, "truncated")


def _refused_id(id_text: str, keep: Keep) -> bool:
    """Whether ``_parse_candump`` leaves a data frame of this ID unparsed: in range, not an error
    frame, and refused by ``keep``."""
    can_id = int(id_text, 16)
    eight_digits = len(id_text) == 8
    if can_id > (CAN_ERR_FLAG | CAN_EFF_MASK if eight_digits else CAN_SFF_MASK):
        return False
    if eight_digits and can_id & CAN_ERR_FLAG:
        return False
    return not keep(can_id & CAN_EFF_MASK, eight_digits)


def _parse_candump(
    text: str, line_no: int, keep: Keep | None = None, match: re.Match[str] | None = None
) -> FrameRecord | BadLine | _Refused:
    """One line (``match``: its match of _CANDUMP, taken already by the caller); a data frame
    ``keep`` refuses is checked the same but left unparsed."""
    if match is None:
        match = _CANDUMP.match(text)
    if match is None:
        return BadLine(None, "can", line_no, text[:80])
    stamp, _, id_text, payload = match.groups()
    remote = payload.startswith("R")
    if not remote and len(payload) % 2:
        return BadLine(None, "can", line_no, text[:80])
    can_id = int(id_text, 16)
    eight_digits = len(id_text) == 8
    is_error_frame = eight_digits and bool(can_id & CAN_ERR_FLAG)
    # Bits candump never prints: above 11 bits in a standard ID, the EFF/RTR flags in 8 digits.
    if len(payload) > 16 or can_id > (
        CAN_ERR_FLAG | CAN_EFF_MASK if eight_digits else CAN_SFF_MASK
    ):
        return BadLine(None, "can", line_no, text[:80])
    if keep is not None and _refused_id(id_text, keep):
        return float(stamp), text
    data = b"" if remote else bytes.fromhex(payload)
    return FrameRecord(
        float(stamp),
        can_id & CAN_EFF_MASK,
        data,
        is_error_frame,
        is_extended=eight_digits and not is_error_frame,
    )


def _checked_clock(
    records: Iterable[_Numbered], keep: Keep | None = None, clock: _Clock | None = None
) -> Iterator[FrameRecord | BadLine | SetAside]:
    """Frames whose stamps one hostile line cannot push off the log's clock; one record per input.

    A stamp that is not finite or is negative is ``time_invalid`` (0 is kept: relative logs start
    there). A frame more than MAX_UNCONFIRMED_JUMP_S after the running time waits for the next
    frame: if that one is not earlier than the jump's own stamp minus the bound, the jump is real
    (a logger restart, a quiet bus) and is honoured, otherwise it is ``time_jump`` and the running
    time stays. The first frame is judged the same way against the second. A jump that no frame
    follows (the end of the log, or CAN_LOOKAHEAD_LINES bad lines) is unconfirmed, except the first
    frame, which nothing contradicts. A stamp before the running time is passed on for the engine
    to drop, and the running time stays: one ``can_time_backwards``. A BadLine takes the running
    time (None before any frame), so that a merge by time places it beside its neighbours.

    A frame on the common path that ``keep`` refuses (a data frame of an ID nobody decodes) is
    counted instead of handed over, and the count goes out as one SetAside before the next record.
    ``clock`` holds the running time and that count: ``_numbered_lines`` counts such frames into
    it itself when given it.
    """
    c = _Clock() if clock is None else clock
    held: list[BadLine] = []  # lines after the pending jump, in file order

    def settle(confirmed: bool) -> Iterator[FrameRecord | BadLine]:
        nonlocal held
        assert c.pending is not None
        jump_line, jump_text, jump = c.pending
        if confirmed:
            c.running = jump.time
            yield jump
        else:
            yield BadLine(c.running, "can", jump_line, jump_text, "time_jump")
        yield from (replace(bad, time=c.running) for bad in held)
        c.pending, held = None, []

    def handed_over() -> SetAside:
        out = SetAside(c.aside_time, c.aside)
        c.aside = 0
        return out

    for line_no, text, parsed in records:
        if type(parsed) is tuple:
            time = parsed[0]
            running = c.running
            if (
                c.pending is None
                and running is not None
                and time >= 0.0
                and time - running <= MAX_UNCONFIRMED_JUMP_S
            ):
                if time > running:
                    c.running = time
                c.set_aside(time)
                continue
            parsed = _parse_candump(parsed[1], line_no)
        record = cast(FrameRecord | BadLine, parsed)
        running = c.running
        if c.pending is None and running is not None and type(record) is FrameRecord:
            # The common frame, what the rules below make of it: finite (>= 0, and at most the
            # bound past a finite running time), no jump.
            time = record.time
            if time >= 0.0 and time - running <= MAX_UNCONFIRMED_JUMP_S:
                if time > running:
                    c.running = time
                if keep is not None and not (
                    record.is_error_frame or keep(record.frame_id, record.is_extended)
                ):
                    c.set_aside(time)
                    continue
                if c.aside:
                    yield handed_over()
                yield record
                continue
        if c.aside:
            yield handed_over()
        if isinstance(record, FrameRecord) and not (
            math.isfinite(record.time) and record.time >= 0.0
        ):
            record = BadLine(None, "can", line_no, text, "time_invalid")
        if isinstance(record, BadLine):
            if c.pending is None:
                yield replace(record, time=c.running)
                continue
            held.append(record)
            if len(held) >= CAN_LOOKAHEAD_LINES:
                yield from settle(confirmed=c.running is None)
            continue
        if c.pending is not None:
            yield from settle(confirmed=record.time > c.pending[2].time - MAX_UNCONFIRMED_JUMP_S)
        if c.running is None or record.time - c.running > MAX_UNCONFIRMED_JUMP_S:
            c.pending = (line_no, text, record)
            continue
        c.running = max(c.running, record.time)
        yield record
    if c.aside:
        yield handed_over()
    if c.pending is not None:
        yield from settle(confirmed=c.running is None)


def read_can_log(
    path: str | Path, keep: Keep | None = None
) -> Iterator[FrameRecord | BadLine | SetAside]:
    """Any log python-can reads (.asc, .blf, .trc, ...); candump .log/.candump by our own reader,
    which sets aside the frames ``keep`` refuses (``read_candump``)."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"CAN log {path} does not exist")
    plain = path.with_suffix("") if path.suffix == ".gz" else path
    if plain.suffix in (".log", ".candump", ".txt"):
        return read_candump(path, keep)
    return _read_python_can(path, keep)


def _read_python_can(
    path: Path, keep: Keep | None = None
) -> Iterator[FrameRecord | BadLine | SetAside]:
    """A python-can log through the same clock checks; ``line_no`` is the message's number."""
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise SourceError(f"cannot read CAN log {path}: {exc}") from None
    with reader:
        yield from _checked_clock(_numbered_messages(reader), keep)


def _numbered_messages(messages: Iterable[can.Message]) -> Iterator[_Numbered]:
    """Classic CAN frames as records; a CAN FD frame is malformed here, as in the candump reader."""
    for n, msg in enumerate(messages, 1):
        data = bytes(msg.data or b"")
        text = f"{msg.arbitration_id:X}#{data.hex().upper()}"[:80]
        if msg.is_fd or len(data) > 8:
            yield n, text, BadLine(None, "can", n, text)
            continue
        record = FrameRecord(
            float(msg.timestamp),
            msg.arbitration_id,
            data,
            msg.is_error_frame,
            is_extended=msg.is_extended_id and not msg.is_error_frame,
        )
        yield n, text, record


# An NMEA line's ordering time more than this from the running time must be confirmed by the next
# line that tells the two apart (an outage's end is confirmed by the lines after it).
MAX_UNCONFIRMED_NMEA_JUMP_S = MAX_UNCONFIRMED_TIME_JUMP_S
# How many timed lines after a jump may be read to decide it. After an RMC with a new date, the
# GGA of its epoch cannot tell (it has no date); the next RMC or ZDA can, one epoch on.
NMEA_LOOKAHEAD_TIMED_LINES = 8
# How many lines (timed or not) may wait behind an undecided jump: a bound on the memory one line
# costs.
NMEA_LOOKAHEAD_LINES = 256

_TIME_FIELD = re.compile(r"^\$..(RMC|GGA|GLL|ZDA|GNS),([^,*]*)")
_RMC_DATE = re.compile(r"^\$..RMC,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,[^,]*,([^,*]*)")
_ZDA_DATE = re.compile(r"^\$..ZDA,[^,]*,([0-9]{2}),([0-9]{2}),([0-9]{4})[,*]")


@dataclass(frozen=True, slots=True)
class _Stamp:
    """What one line says of the time: its time of day and, for RMC and ZDA, its date."""

    tod: TimeOfDay
    date: dt.date | None

    def utc(self, clock: DayClock) -> float | None:
        """The line's UNIX time on ``clock``, which it advances."""
        return (
            clock.dated(self.date, self.tod) if self.date is not None else clock.undated(self.tod)
        )


def read_nmea_file(path: str | Path) -> Iterator[SentenceRecord]:
    """NMEA lines stamped with the receiver's own UTC, for merging with a CAN log; streamed.

    NMEA carries only the time of day in most sentences and the date in RMC and
    ZDA, so each line takes the date of the last dated line (lines before the
    first take the first's), rolled over at midnight (``DayClock``); a line
    without a time field takes the time of the line before it. Lines are
    yielded in file order, one record per non-empty line, text unchanged.

    The time only orders the merge, which needs each stream sorted, so one
    hostile line must not move the rest: a time more than
    MAX_UNCONFIRMED_NMEA_JUMP_S from the running time is honoured only when the
    first later line that tells the two apart (within NMEA_LOOKAHEAD_TIMED_LINES
    timed lines) agrees with it rather than with the running time; otherwise
    the line keeps the running time and its date is not taken. The parser still
    reads the line's own time; the engine judges it against the CAN clock.

    The file is opened here (SourceError if it cannot be), read as it is consumed.
    """
    path = Path(path)
    try:
        handle = open_text_log(path)
    except FileNotFoundError:
        raise SourceError(f"NMEA file {path} does not exist") from None
    except OSError as exc:
        raise SourceError(f"cannot read NMEA file {path}: {exc.strerror}") from None
    try:
        start = _first_agreed_time(handle)
        handle.seek(0)
    except (OSError, EOFError) as exc:
        handle.close()
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise SourceError(f"cannot read NMEA file {path}: {reason}") from None
    return _cut_short_is_an_error(_ordered(handle, start), path)


def _cut_short_is_an_error(
    records: Iterator[SentenceRecord], path: Path
) -> Iterator[SentenceRecord]:
    """A compressed NMEA file that ends early stops the replay with what to do, not a traceback."""
    try:
        yield from records
    except (OSError, EOFError) as exc:
        raise SourceError(
            f"NMEA file {path} ends early ({exc}): the compressed stream is cut short or corrupt; "
            f"replay what it holds with: zcat {path} > PLAIN.nmea (zcat stops at the cut)"
        ) from None


def _stamp(text: str) -> _Stamp | None:
    match = _TIME_FIELD.match(text)
    if match is None:
        return None
    try:
        tod = parse_time_of_day(match.group(2))
    except NmeaRejected:
        return None  # the parser will reject this line; it keeps the previous time for ordering
    return _Stamp(tod, _line_date(text))


def _line_date(text: str) -> dt.date | None:
    """The date an RMC or ZDA line carries, None for any other line or an unreadable date."""
    if (match := _RMC_DATE.match(text)) is not None:
        try:
            return parse_ddmmyy(match.group(1))
        except NmeaRejected:
            return None
    if (match := _ZDA_DATE.match(text)) is not None:
        try:
            return parse_zda_date(match.group(1), match.group(2), match.group(3))
        except NmeaRejected:
            return None
    return None


def _first_agreed_time(lines: Iterable[str]) -> tuple[DayClock, float] | None:
    """The clock and time at the first dated line the next dated line agrees with (else the first).

    So that one hostile first RMC does not date the lines before it, nor start the running time.
    """
    first: tuple[DayClock, float] | None = None
    previous: tuple[DayClock, float] | None = None
    for line in lines:
        stamp = _stamp(line.strip())
        if stamp is None or stamp.date is None:
            continue
        clock = DayClock()
        current = (clock, clock.dated(stamp.date, stamp.tod))
        if previous is not None and abs(current[1] - previous[1]) <= MAX_UNCONFIRMED_NMEA_JUMP_S:
            return previous
        first = first or current
        previous = current
    return first


def _ordered(handle: TextIO, start: tuple[DayClock, float] | None) -> Iterator[SentenceRecord]:
    with handle:
        clock, running = start if start is not None else (DayClock(), None)
        entries = ((text, _stamp(text)) for text in (line.strip() for line in handle) if text)
        ahead: deque[tuple[str, _Stamp | None]] = deque()
        # Lines before the first accepted time wait for it: the start time is a later line's.
        held: list[str] | None = []
        while True:
            if not ahead:
                entry = next(entries, None)
                if entry is None:
                    break
                ahead.append(entry)
            text, stamp = ahead.popleft()
            accepted = False
            if stamp is not None:
                trial = clock.copy()
                utc = stamp.utc(trial)
                accepted = utc is not None and (
                    running is None
                    or abs(utc - running) <= MAX_UNCONFIRMED_NMEA_JUMP_S
                    or _confirmed(utc, trial, clock, running, ahead, entries)
                )
                if accepted:
                    clock, running = trial, utc
            if held is not None and not accepted and len(held) < NMEA_LOOKAHEAD_LINES:
                held.append(text)
                continue
            if held is not None:
                yield from (_sentence(running, line) for line in held)
                held = None
            yield _sentence(running, text)
        yield from (_sentence(running, line) for line in held or ())


def _sentence(running: float | None, line: str) -> SentenceRecord:
    return (
        SentenceRecord(0.0, line, timed=False) if running is None else SentenceRecord(running, line)
    )


def _confirmed(
    jump_utc: float,
    after: DayClock,
    before: DayClock,
    running: float,
    ahead: deque[tuple[str, _Stamp | None]],
    entries: Iterator[tuple[str, _Stamp | None]],
) -> bool:
    """Whether the first later line telling the jump from the running time agrees with the jump.

    Each later line is read on both clocks: a GGA after an RMC with a new date says the same on
    both (it has no date) and decides nothing. Lines read ahead stay in ``ahead`` for the caller.
    """
    timed = 0
    index = 0
    while timed < NMEA_LOOKAHEAD_TIMED_LINES:
        if index == len(ahead):
            entry = next(entries, None) if len(ahead) < NMEA_LOOKAHEAD_LINES else None
            if entry is None:
                return False
            ahead.append(entry)
        _, stamp = ahead[index]
        index += 1
        if stamp is None:
            continue
        timed += 1
        with_jump, without = stamp.utc(after.copy()), stamp.utc(before.copy())
        agrees = with_jump is not None and abs(with_jump - jump_utc) <= MAX_UNCONFIRMED_NMEA_JUMP_S
        stays = without is not None and abs(without - running) <= MAX_UNCONFIRMED_NMEA_JUMP_S
        if agrees != stays:
            return agrees
        if not agrees:
            return False  # a third time: neither the jump nor the running time is confirmed
    return False
