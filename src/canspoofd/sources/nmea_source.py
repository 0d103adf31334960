"""Live GPS input: NMEA lines from a serial port (with reconnect) or paced from a file.

Serial: pyserial opens and configures the port (baud rate, 8N1, raw mode) and
leaves its descriptor non-blocking; the event loop watches it with
``add_reader`` and each readiness gives one ``os.read``. We read the fd
ourselves instead of ``Serial.read`` because that is written for blocking reads
with a timeout, and a readiness callback wants exactly one non-blocking read
that says plainly whether it got bytes, nothing yet (EAGAIN), end of file or an
error. No thread is needed: a tty fd works with select/epoll, and the loop
thread is the one that owns the engine.

Each line is stamped with its receive time, when the bytes were read, by the
stamp function the daemon passes in (``ReceiveClock.now``: the clock the CAN
frames share, which a wall-clock step does not move; see clock.py); the
receiver's UTC in the sentence is not used as the engine's time live.

An unplug shows up as a read error (EIO; a pty whose master closed), an end of
file, or the device file vanishing or being replaced (checked every second,
since some drivers go silent instead of failing). Then the port is closed and
re-opened at the same path by the reconnect supervisor (supervisor.py), with
exponential backoff that starts again from the shortest wait once lines flow.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import re
import stat
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import serial

from canspoofd.errors import SourceError
from canspoofd.log import get_logger
from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff
from canspoofd.sources.clock import ReceiveClock
from canspoofd.sources.logs import SentenceRecord, read_nmea_file
from canspoofd.sources.supervisor import Sleep, SourceState, Supervisor

if TYPE_CHECKING:
    from structlog.typing import FilteringBoundLogger

LineHandler = Callable[[str, float], None]  # (line, receive time in UNIX seconds)
FrameHandler = Callable[[bytes, float], None]  # (a whole UBX frame, receive time)
Stamp = Callable[[], float]  # the receive time now, in UNIX seconds (ReceiveClock.now)

# An NMEA sentence is at most 82 characters; this much without a newline is noise (a wrong
# baud rate, a binary packet), counted by the splitter; a sentence begun at its end is kept.
MAX_LINE_BYTES = 1024
READ_CHUNK = 4096
# A file's recorded pause longer than this is replayed as this long: a gap in a
# recording should look like a GPS outage, not stall the daemon for hours.
MAX_FILE_GAP_S = 10.0


class _LineSplitter:
    """Bytes from the port to NMEA lines and UBX frames; whatever is neither is counted as noise.

    A sentence starts at '$' (or '!', encapsulation) and ends at CR LF (NMEA 0183
    section 5.3), and is printable ASCII. Receivers put binary protocols on the
    same port. A u-blox UBX frame (sync 0xB5 0x62, class, id, little-endian length,
    payload, 8-bit Fletcher checksum over class to payload: u-blox M8 protocol
    specification, UBX-13003221, section 32.4) whose checksum holds is taken out
    whole, even where its payload holds '\n' or '$', and kept for ``take_frames``.
    Other binary may hold '\n' and '$' too; so a line is taken from its last start
    delimiter, and what comes before it, a line without one, or one that is not
    printable is noise. ``noise_bytes`` counts every byte that is neither in a
    line or frame handed on nor its line end, ``noise_lines`` the lines and
    overflows that held any; ``ubx_frames`` the frames taken.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._frames: list[bytes] = []
        self._scan_from = 0  # a UBX sync before this offset is known not to start a frame
        self.noise_bytes = 0
        self.noise_lines = 0
        self.ubx_frames = 0

    def feed(self, data: bytes) -> list[str]:
        self._buffer += data
        lines: list[str] = []
        while True:
            end = self._buffer.find(b"\n")
            sync = self._buffer.find(UBX_SYNC, self._scan_from)
            if sync >= 0 and (end < 0 or sync < end):
                taken = self._frame_at(sync)
                if taken is None:
                    break  # a frame not yet whole: wait for the rest
                if taken:
                    continue
            if end < 0:
                break
            raw = bytes(self._buffer[:end])
            self._drop(end + 1)
            if (line := self._sentence(raw)) is not None:
                lines.append(line)
        if len(self._buffer) > MAX_LINE_BYTES + UBX_MAX_FRAME_BYTES:
            # No line end this long: keep a sentence that may have begun, drop the rest as noise.
            start = _last_start(self._buffer)
            cut = (
                start
                if start >= 0 and len(self._buffer) - start <= MAX_LINE_BYTES
                else len(self._buffer)
            )
            self._noise(cut)
            self._drop(cut)
        return lines

    def take_frames(self) -> list[bytes]:
        """The UBX frames split out since the last call, in order."""
        frames, self._frames = self._frames, []
        return frames

    def _frame_at(self, sync: int) -> bool | None:
        """Take the UBX frame at ``sync``: True if taken, False if it is none, None if the bytes
        so far cannot tell."""
        buffer = self._buffer
        if len(buffer) < sync + 6:
            return None
        size = 8 + (buffer[sync + 4] | buffer[sync + 5] << 8)
        if size > UBX_MAX_FRAME_BYTES:
            self._scan_from = sync + 1
            return False
        if len(buffer) < sync + size:
            return None
        frame = bytes(buffer[sync : sync + size])
        if _fletcher(frame[2:-2]) != frame[-2:]:
            self._scan_from = sync + 1
            return False
        self._noise(sync)  # what came before the frame on its line: no sentence ends there
        self._drop(sync + size)
        self._frames.append(frame)
        self.ubx_frames += 1
        return True

    def _drop(self, count: int) -> None:
        del self._buffer[:count]
        self._scan_from = max(0, self._scan_from - count)

    def _sentence(self, raw: bytes) -> str | None:
        """The sentence ending a line (``raw``, without its LF), or None."""
        text = raw.rstrip(b"\r\0 ")
        if not text:
            return None  # a blank line
        start = _last_start(text)
        if start < 0 or not _PRINTABLE.fullmatch(text, start):
            self._noise(len(raw) + 1)  # the LF too: it was the noise's byte, not a sentence's end
            return None
        self._noise(start)
        return text[start:].decode("ascii")

    def _noise(self, count: int) -> None:
        if count:
            self.noise_bytes += count
            self.noise_lines += 1

    def reset(self) -> None:
        # A half line from before an unplug would corrupt the next sentence.
        self._buffer.clear()
        self._frames.clear()
        self._scan_from = 0


UBX_SYNC = b"\xb5\x62"
# The largest UBX frame taken whole. The messages canspoofd reads are under 100 bytes; a longer
# one (RXM-RAWX, NAV-SAT with many satellites) is noise, and waiting for more would hold back
# the sentences behind a forged length.
UBX_MAX_FRAME_BYTES = 1024


def _fletcher(body: bytes) -> bytes:
    """The UBX checksum: 8-bit Fletcher over class, id, length and payload."""
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return bytes((ck_a, ck_b))


_PRINTABLE = re.compile(rb"[\x20-\x7e]+")


def _last_start(data: bytes | bytearray) -> int:
    """Where the last sentence start delimiter is, -1 if none."""
    return max(data.rfind(b"$"), data.rfind(b"!"))


def open_error(path: str, exc: BaseException) -> SourceError:
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT:
        return SourceError(
            f"GPS port {path} does not exist: plug in the receiver "
            "(ls /dev/ttyUSB* /dev/ttyACM*) or pass --gps PORT|NMEA-FILE"
        )
    if code in (errno.EACCES, errno.EPERM):
        return SourceError(
            f"permission denied opening GPS port {path}: add the user to the dialout "
            "group (usermod -aG dialout USER, then log in again)"
        )
    if code == errno.EBUSY:
        return SourceError(f"GPS port {path} is busy: stop the other reader (gpsd, ModemManager)")
    return SourceError(
        f"cannot open GPS port {path} as a serial port ({exc}): pass a tty such as "
        "/dev/ttyUSB0 or an NMEA file with --gps"
    )


class LineStream:
    """What a supervised link that reads NMEA lines (the serial port, gpsd) shares: the splitter,
    the receive stamps and the line counters. A subclass sets ``supervisor`` and ``_log``."""

    supervisor: Supervisor
    _log: FilteringBoundLogger

    def __init__(self, on_line: LineHandler, stamp: Stamp | None) -> None:
        self._on_line = on_line
        self._stamp: Stamp = stamp or ReceiveClock().now
        self._splitter = _LineSplitter()
        self.lines = 0
        self.last_line_monotonic: float | None = None
        self._last_stamp = 0.0

    @property
    def state(self) -> SourceState:
        return self.supervisor.state

    @property
    def failures(self) -> int:
        return self.supervisor.failures

    @property
    def reconnects(self) -> int:
        return self.supervisor.reconnects

    @property
    def noise_bytes(self) -> int:
        """Bytes read that were no sentence (a binary protocol, a wrong baud rate)."""
        return self._splitter.noise_bytes

    @property
    def noise_lines(self) -> int:
        return self._splitter.noise_lines

    def line_counters(self) -> dict[str, int]:
        """The figures every line source has, by the daemon's status names."""
        return {
            "gps_lines": self.lines,
            "gps_failures": self.failures,
            "gps_reconnects": self.reconnects,
            "gps_noise_bytes": self.noise_bytes,
            "gps_noise_lines": self.noise_lines,
        }

    def _read_stamp(self) -> float:
        """The receive time of what was just read. Lines read in one go share a stamp; a fix must
        still be later than the one before (the engine drops it otherwise), so it is nudged past
        the last stamp. Only within a second: the receive clock does not step, so anything more
        is a bug to see, not hide."""
        received = self._stamp()
        if self._last_stamp - 1.0 < received <= self._last_stamp:
            received = self._last_stamp + 1e-6
        return received

    def _counted(self) -> None:
        """One more line (or report) handed on: counted, and the link is alive."""
        self.lines += 1
        self.last_line_monotonic = time.monotonic()
        self.supervisor.progressed()

    def _deliver(self, line: str, received: float) -> float:
        """Hand one line on at ``received``; the stamp the next line of the read gets."""
        self._counted()
        try:
            self._on_line(line, received)
        except Exception:  # a handler bug must not look like the link going away
            self._log.exception("gps_line_handler_failed")
        self._last_stamp = received
        return received + 1e-6


class SerialNmeaSource(LineStream):
    """A supervised serial port: ``open()`` once (may raise), ``run()`` until cancelled."""

    def __init__(
        self,
        path: str,
        baud: int,
        on_line: LineHandler,
        *,
        backoff: Backoff = DEFAULT_BACKOFF,
        sleep: Sleep = asyncio.sleep,
        check_period_s: float = 1.0,
        stamp: Stamp | None = None,
        on_ubx: FrameHandler | None = None,
    ) -> None:
        super().__init__(on_line, stamp)
        self.path = path
        self.baud = baud
        self._on_ubx = on_ubx
        self._check_period_s = check_period_s
        self._log = get_logger("gps", port=path)
        self.supervisor = Supervisor(
            "gps",
            self,
            self._log,
            retry_on=(OSError, serial.SerialException, ValueError),
            backoff=backoff,
            sleep=sleep,
        )
        self._port: serial.Serial | None = None
        self._device: tuple[int, int] | None = None  # (st_dev, st_ino) of what we opened
        self._fd: int | None = None

    @property
    def ubx_frames(self) -> int:
        """Whole UBX frames split out of the stream."""
        return self._splitter.ubx_frames

    def counters(self) -> dict[str, int]:
        """This source's figures for the daemon's status, by name."""
        return {**self.line_counters(), "gps_ubx_frames": self.ubx_frames}

    def open(self) -> None:
        """The first open: a failure is a one-line SourceError and the daemon does not start."""
        try:
            self._open_port()
        except (OSError, serial.SerialException, ValueError) as exc:
            raise open_error(self.path, exc) from None
        self._log.info("gps_open", baud=self.baud, device=os.path.realpath(self.path))

    def _open_port(self) -> None:
        port = serial.Serial(port=self.path, baudrate=self.baud, timeout=0)
        fd = port.fileno()
        os.set_blocking(fd, False)
        st = os.fstat(fd)
        self._port, self._fd, self._device = port, fd, (st.st_dev, st.st_ino)
        self._splitter.reset()
        self.supervisor.state = SourceState.UP

    async def run(self) -> NoReturn:
        """Serve the port; on failure close it and re-open it with backoff. Runs until cancelled."""
        if self._port is None:
            raise RuntimeError("SerialNmeaSource.run() before open()")
        await self.supervisor.run()

    # -- the supervised link (supervisor.Link) --------------------------------------------

    async def serve(self) -> BaseException:
        """Hand lines to on_line until the port fails or its device goes; return why."""
        fd = self._fd
        if fd is None:
            raise RuntimeError("SerialNmeaSource.serve() without a port")
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[BaseException] = loop.create_future()

        def fail(exc: BaseException) -> None:
            loop.remove_reader(fd)  # a hung-up tty stays readable: stop the callbacks now
            if not failed.done():
                failed.set_result(exc)

        loop.add_reader(fd, self._on_readable, fd, fail)
        while not failed.done():
            await asyncio.wait([failed], timeout=self._check_period_s)
            if not failed.done() and (gone := self._device_gone()) is not None:
                fail(gone)
        return failed.result()

    async def drop(self) -> None:
        self._close_port()

    def reopen(self) -> Mapping[str, object]:
        self._open_port()
        return {"device": os.path.realpath(self.path)}

    # -- reading --------------------------------------------------------------------------

    def _on_readable(self, fd: int, fail: Callable[[BaseException], None]) -> None:
        try:
            data = os.read(fd, READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EIO: the device or the pty's other side went away
            fail(exc)
            return
        if not data:
            fail(EOFError("end of file on the serial port"))
            return
        received = self._read_stamp()
        for line in self._splitter.feed(data):
            received = self._deliver(line, received)
        # The frames of this read after its lines: both carry the read's stamp, and the engine
        # orders nothing by a receiver's word.
        for frame in self._splitter.take_frames():
            if self._on_ubx is not None:
                try:
                    self._on_ubx(frame, received)
                except Exception:
                    self._log.exception("gps_ubx_handler_failed")

    def _device_gone(self) -> BaseException | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return FileNotFoundError(errno.ENOENT, f"{self.path} disappeared")
        except OSError as exc:
            return exc
        if (st.st_dev, st.st_ino) != self._device:
            return OSError(errno.ENODEV, f"{self.path} now points to another device")
        return None

    def _close_port(self) -> None:
        port, self._port, self._fd = self._port, None, None
        if port is not None:
            # Closing a vanished device can fail; the fd is released either way.
            with contextlib.suppress(OSError, serial.SerialException):
                port.close()

    async def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(ValueError, OSError):
                asyncio.get_running_loop().remove_reader(self._fd)
        self._close_port()
        self.supervisor.state = SourceState.CLOSED


class NmeaFileSource:
    """An NMEA recording fed at its recorded rate, each line stamped with its live receive time."""

    def __init__(
        self,
        path: str,
        on_line: LineHandler,
        *,
        sleep: Sleep = asyncio.sleep,
        stamp: Stamp | None = None,
    ) -> None:
        self.path = path
        self._on_line = on_line
        self._sleep = sleep
        self._stamp: Stamp = stamp or ReceiveClock().now
        self._log = get_logger("gps", file=path)
        self._records: Iterator[SentenceRecord] | None = None
        self.state = SourceState.CLOSED
        self.lines = 0
        self.failures = 0
        self.reconnects = 0
        self.last_line_monotonic: float | None = None

    def counters(self) -> dict[str, int]:
        """This source's figures for the daemon's status, by name."""
        return {
            "gps_lines": self.lines,
            "gps_failures": self.failures,
            "gps_reconnects": self.reconnects,
        }

    def open(self) -> None:
        self._records = read_nmea_file(self.path)  # SourceError if unreadable; read as it is played
        self.state = SourceState.UP
        self._log.info("gps_file_open")

    async def run(self) -> None:
        if self._records is None:
            raise RuntimeError("NmeaFileSource.run() before open()")
        previous: float | None = None
        due = time.monotonic()
        for record in self._records:
            if previous is not None and record.time > previous:
                due += min(record.time - previous, MAX_FILE_GAP_S)
            if record.time > 0:
                previous = record.time
            wait = due - time.monotonic()
            if wait > 0:
                await self._sleep(wait)
            self.lines += 1
            self.last_line_monotonic = time.monotonic()
            try:
                self._on_line(record.line, self._stamp())
            except Exception:
                self._log.exception("gps_line_handler_failed")
        self.state = SourceState.FINISHED
        self._log.warning("gps_file_finished", lines=self.lines)

    async def close(self) -> None:
        if self.state is not SourceState.FINISHED:
            self.state = SourceState.CLOSED


GpsSource = SerialNmeaSource | NmeaFileSource


def open_gps_source(
    path: str,
    baud: int,
    on_line: LineHandler,
    *,
    backoff: Backoff = DEFAULT_BACKOFF,
    stamp: Stamp | None = None,
    on_ubx: FrameHandler | None = None,
) -> GpsSource:
    """A regular file is a recording to pace; anything else (a tty, a link to one) a serial port.

    ``stamp`` gives each line its receive time (default: a ReceiveClock of its own); a serial
    port hands its whole UBX frames to ``on_ubx``."""
    try:
        is_file = stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        is_file = False
    if is_file or (
        not Path(path).exists()
        and not path.startswith("/dev/")
        and Path(path).suffix.lower() in (".nmea", ".txt", ".log")
    ):
        source: GpsSource = NmeaFileSource(path, on_line, stamp=stamp)
    else:
        source = SerialNmeaSource(path, baud, on_line, backoff=backoff, stamp=stamp, on_ubx=on_ubx)
    source.open()
    return source
