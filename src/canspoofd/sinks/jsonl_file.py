"""Events as bare JSON lines appended to a file (`--events PATH`), the replay format."""

from __future__ import annotations

from pathlib import Path

from canspoofd.errors import SourceError
from canspoofd.events import Event


class JsonLinesFile:
    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Append: a restart by systemd must not erase the alerts of the previous run.
            self._handle = path.open("a", buffering=1)
        except OSError as exc:
            raise SourceError(f"cannot open events file {path}: {exc.strerror}: pass a writable "
                              "--events PATH (under systemd: /var/lib/canspoofd/, the StateDirectory)") from None

    def publish(self, event: Event) -> None:
        # Line-buffered: each event is on disk (in the page cache) before the next input is read.
        self._handle.write(event.to_json() + "\n")

    def close(self) -> None:
        self._handle.close()
