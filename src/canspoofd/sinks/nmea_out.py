"""A trusted NMEA stream (`--nmea-out PATH`) for a navigation app or gpsd.

While the GPS is trusted, the receiver's own sentences go out unchanged
(``forward``). While it is lost, suspect or spoofed, the receiver's sentences
are withheld (a spoofed position must never reach the nav app) and an RMC
is synthesised instead from each of the engine's ``position`` events with
source ``reconstructed`` (``publish``): mode indicator ``E``, NMEA 2.3's
"estimated (dead reckoning)", with the event's time as UTC, its position,
speed and course. No GGA goes with it: its satellites field would be 0, which
gpsd takes for no fix; gpsd reports the RMC as TPV ``status`` 5 (DR). The
daemon sets ``trusted`` before it hands over each input's line and events.

PATH:

- does not exist, or is a symlink into /dev/pts (ours, perhaps left by a run
  that did not shut down cleanly): a pty is created and PATH becomes a symlink
  to its slave, the convention gpsd and socat use, so ``gpsd /run/canspoofd/nmea``
  or ``cat PATH`` reads it. We hold the slave open too, so the pty outlives
  its readers; what a reader writes back (gpsd's probes) is read and discarded.
  Unread output beyond ``max_backlog`` bytes (no reader, or a slow one) is
  discarded from the oldest end, so a reader that opens PATH gets fresh
  sentences, not a stale queue. The symlink is removed on close (only if it
  still points to our pty).
- is an existing FIFO (or a symlink to one): it is opened for writing
  non-blocking. While nobody has it open for reading, and while more than
  ``max_backlog`` bytes are unread, sentences are dropped; when the reader
  goes away (EPIPE) the FIFO is closed and re-opened once a reader is back.
- anything else is an error at start-up.

Nothing here blocks the event loop: every write is a non-blocking write of
whole lines (the rest of a short write is kept and finished before anything
new is written). Dropped sentences are counted (``dropped``) and logged the
first three times and then at every power of ten.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
import struct
import termios
import tty
from pathlib import Path
from typing import Literal

from canspoofd.core.nmea import format_fix
from canspoofd.errors import SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.events import Event, Position

# About a second of a chatty 10 Hz receiver; gpsd reads each line as it comes.
DEFAULT_MAX_BACKLOG = 2048
OutputKind = Literal["pty", "fifo"]
PTY_PREFIX = "/dev/pts/"


def _unread(fd: int) -> int:
    """Bytes written to ``fd`` that its reader has not read yet (FIONREAD)."""
    (count,) = struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))
    return int(count)


class NmeaOut:
    def __init__(self, path: Path, *, max_backlog: int = DEFAULT_MAX_BACKLOG) -> None:
        self.path = path
        self.max_backlog = max_backlog
        self.log = get_logger("nmea_out", path=str(path))
        self.kind: OutputKind | None = None
        self.device: str | None = None  # the pty slave PATH points to
        self.trusted = True
        self.written = 0  # lines handed to the kernel
        self.dropped = 0  # lines never offered to a reader
        self.synthesised = 0
        self.forwarded = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._fifo: int | None = None
        self._pending = b""

    # -- set-up and tear-down --------------------------------------------------------------

    def open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SourceError(
                f"cannot create {self.path.parent} for --nmea-out: {exc.strerror}"
            ) from None
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            self._open_pty()
            return
        if stat.S_ISLNK(st.st_mode) and os.readlink(self.path).startswith(PTY_PREFIX):
            self._open_pty()  # ours, from a run that did not remove it
            return
        try:
            is_fifo = stat.S_ISFIFO(os.stat(self.path).st_mode)
        except OSError:
            is_fifo = False
        if not is_fifo:
            raise SourceError(
                f"--nmea-out {self.path} exists and is neither a FIFO nor a symlink to a pty: "
                "remove it, or pass a path that does not exist (a pty is created there)"
            )
        self.kind = "fifo"
        self._open_fifo()
        self.log.info("nmea_out_fifo", reader=self._fifo is not None)

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # bytes as written: no echo, no CR/LF translation
            os.set_blocking(master, False)
            os.set_blocking(slave, False)
            name = os.ttyname(slave)
            tmp = self.path.with_name(self.path.name + ".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(name)
            os.replace(tmp, self.path)  # atomic: a reader sees the old link or ours
        except OSError as exc:
            os.close(master)
            os.close(slave)
            raise SourceError(
                f"cannot create the --nmea-out pty at {self.path}: {exc.strerror or exc}"
            ) from None
        self.kind, self.device, self._master, self._slave = "pty", name, master, slave
        self.log.info("nmea_out_pty", device=name)

    def _open_fifo(self) -> int | None:
        """The FIFO's descriptor, or None while it has no reader."""
        try:
            self._fifo = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as exc:
            if exc.errno != errno.ENXIO:  # ENXIO: nobody reading yet, the usual case
                self._drop_log("open_failed", 0, error=exc.strerror)
            return None
        self._pending = b""
        return self._fifo

    def close(self) -> None:
        for fd in (self._master, self._slave, self._fifo):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = self._fifo = None
        if self.kind == "pty" and self.device is not None:
            try:
                if os.readlink(self.path) == self.device:
                    self.path.unlink()
            except OSError:
                pass  # gone already, or not a symlink any more: not ours to remove

    # -- input ----------------------------------------------------------------------------

    def forward(self, line: str) -> None:
        """A receiver sentence the engine accepted: out unchanged, but only while trusted."""
        if self.trusted:
            self.forwarded += 1
            self._write([line])

    def publish(self, event: Event) -> None:
        if self.trusted or not isinstance(event, Position) or event.source != "reconstructed":
            return
        self.synthesised += 1
        rmc, _gga = format_fix(
            event.time,
            event.lat,
            event.lon,
            speed_mps=event.speed_mps or 0.0,
            course_deg=event.course_deg or 0.0,
            satellites=0,
            mode="E",
        )
        # RMC alone: gpsd (3.22) reads a GGA with fewer than 3 satellites as no fix, so each
        # epoch's GGA would be a TPV of mode 1 beside the RMC's mode 2/3; without it, every
        # epoch is one TPV with status 5 (DR) and a fix (measured in tests/test_gpsd.py).
        self._write([rmc])

    # -- output ---------------------------------------------------------------------------

    def _write(self, lines: list[str]) -> None:
        data = "".join(line + "\r\n" for line in lines).encode("ascii", errors="replace")
        if self.kind == "pty":
            if self._master is None:
                self._drop("closed", len(lines))
                return
            fd = self._master
            self._discard_replies(fd)
            self._trim_backlog()
        else:
            fifo = self._fifo if self._fifo is not None else self._open_fifo()
            if fifo is None:
                self._drop("no_reader", len(lines))
                return
            fd = fifo
            try:
                if _unread(fd) > self.max_backlog:
                    self._drop("reader_slow", len(lines))
                    return
            except OSError:
                pass
        try:
            if self._pending:
                self._pending = self._pending[os.write(fd, self._pending) :]
                if self._pending:
                    self._drop("reader_slow", len(lines))
                    return
            sent = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            self._drop("reader_slow", len(lines))
            return
        except BrokenPipeError:
            self._drop("reader_gone", len(lines))
            self._close_fifo()
            return
        except OSError as exc:
            self._drop("write_failed", len(lines), error=exc.strerror)
            if self.kind == "fifo":
                self._close_fifo()
            return
        self._pending = data[sent:]  # a short write: finish the line before anything new
        self.written += len(lines)

    def _discard_replies(self, master: int) -> None:
        while True:  # what a reader wrote to the pty (gpsd probing for a chipset)
            try:
                if not os.read(master, 4096):
                    return
            except OSError:
                return

    def _trim_backlog(self) -> None:
        assert self._slave is not None
        try:
            if _unread(self._slave) <= self.max_backlog:
                return
        except OSError:
            return
        stale = bytearray()
        while True:  # read it ourselves: we learn how many lines nobody got
            try:
                chunk = os.read(self._slave, 65536)
            except OSError:
                break
            if not chunk:
                break
            stale += chunk
        # And what the kernel has not handed to the line discipline yet (a burst of writes).
        with contextlib.suppress(termios.error):
            termios.tcflush(self._slave, termios.TCIFLUSH)
        self._pending = b""  # its head went with the backlog
        self._drop("no_reader_or_slow", stale.count(b"\n"))

    def _close_fifo(self) -> None:
        if self._fifo is not None:
            with contextlib.suppress(OSError):
                os.close(self._fifo)
        self._fifo = None
        self._pending = b""

    def _drop(self, reason: str, lines: int, **extra: object) -> None:
        if lines <= 0:
            return
        before = self.dropped
        self.dropped += lines
        # Log when the count passes 1, 2, 3 or a power of ten.
        crossed = (
            any(worth_logging(n) for n in range(before + 1, self.dropped + 1))
            if lines < 1000
            else True
        )
        if crossed:
            self._drop_log(reason, self.dropped, **extra)

    def _drop_log(self, reason: str, dropped: int, **extra: object) -> None:
        self.log.warning(
            "nmea_out_dropped", reason=reason, dropped=dropped, kind=self.kind, **extra
        )
