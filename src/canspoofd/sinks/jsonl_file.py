"""Events as bare JSON lines appended to a file (`--events PATH`), the replay format.

Each event is one ``os.write`` of a whole line to a descriptor opened with
O_APPEND: no user-space buffer, so a write that fails (ENOSPC on a full disk,
EIO) loses exactly that event, counted in ``write_failed``, and leaves nothing
behind to come out half-written or twice later; the next event simply tries
again. ``reopen()`` (the daemon calls it on SIGHUP) opens the path afresh, so
after logrotate renames the file new events go to a new one.
"""

from __future__ import annotations

import os
from pathlib import Path

from canspoofd.errors import SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.events import Event

# Owner and group: the events carry GPS positions, personal data.
FILE_MODE = 0o640


class JsonLinesFile:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.log = get_logger("events_file", path=str(path))
        self.written = 0
        self.write_failed = 0
        self.reopen_failed = 0
        self._failing_since: int | None = (
            None  # write_failed when the current run of failures began
        )
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = self._open()
        except OSError as exc:
            raise SourceError(
                f"cannot open events file {path}: {exc.strerror}: pass a writable "
                "--events PATH (under systemd: /var/lib/canspoofd/, the StateDirectory)"
            ) from None

    def _open(self) -> int:
        # Append: a restart by systemd must not erase the alerts of the previous run. Non-blocking,
        # which a regular file ignores: a FIFO with no reader fails the open (ENXIO) instead of
        # hanging it, and one whose reader stalls loses events (EAGAIN, counted), never detection.
        return os.open(
            self.path,
            os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC | os.O_NONBLOCK,
            FILE_MODE,
        )

    def publish(self, event: Event) -> None:
        line = (event.to_json() + "\n").encode()
        try:
            written = os.write(self._fd, line)
            while written < len(line):  # a short write (a disk filling up): the rest, or the error
                written += os.write(self._fd, line[written:])
        except OSError as exc:
            self.write_failed += 1
            if self._failing_since is None:
                self._failing_since = self.write_failed - 1
            if worth_logging(self.write_failed):
                self.log.error(
                    "events_write_failed",
                    error=exc.strerror or str(exc),
                    events_lost=self.write_failed,
                    event_kind=event.kind,
                )
            return
        self.written += 1
        if self._failing_since is not None:
            self.log.warning(
                "events_write_resumed", events_lost=self.write_failed - self._failing_since
            )
            self._failing_since = None

    def reopen(self) -> bool:
        """Open the path again (after a rotation); on failure keep writing where we were."""
        try:
            fd = self._open()
        except OSError as exc:
            self.reopen_failed += 1
            self.log.error(
                "events_reopen_failed", error=exc.strerror or str(exc), count=self.reopen_failed
            )
            return False
        old, self._fd = self._fd, fd
        os.close(old)
        self.log.info("events_reopened")
        return True

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
