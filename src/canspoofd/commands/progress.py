"""Progress of the offline commands: a tqdm bar on stderr when it is a terminal, else nothing.

A bar is for a person watching: in a pipe, a CI log or journald its carriage returns are noise,
so off a terminal the bar is silent and a command says only what it says at the end. tqdm is
imported here, inside the functions, only once a terminal is found: the daemon, which imports
every command module through the CLI, never loads it.

The log lines of a command (structlog's, ``log.configure``) share stderr with the bar: they go
through ``log_stream``, which writes each whole line above the bar (``tqdm.write``), never into it.
"""

from __future__ import annotations

import io
import os
import sys
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self, TextIO, cast

# tqdm redraws at most this often (s): its default of 0.1 s, a terminal's refresh and no more.
MIN_INTERVAL_S = 0.1
# The size of a terminal that does not say its own (a pty nobody sized, a serial console), where
# tqdm would draw nothing (it reads 0 x 0 as no room): the VT100's 80 columns and 24 lines.
DEFAULT_SIZE = (80, 24)


def on_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is a terminal (a closed or odd stream is not)."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError, OSError):
        return False


def terminal_size(stream: TextIO) -> tuple[int, int]:
    """Columns and lines of the terminal, the columns less one as tqdm takes them (a line that
    reaches the last column wraps on some terminals); ``DEFAULT_SIZE`` for a side it says is 0."""
    try:
        size = os.get_terminal_size(stream.fileno())
        width, height = size.columns, size.lines
    except (AttributeError, ValueError, OSError, io.UnsupportedOperation):
        width = height = 0
    return (width if width > 0 else DEFAULT_SIZE[0]) - 1, height if height > 0 else DEFAULT_SIZE[1]


class Progress:
    """One tqdm bar on ``stream`` (default stderr) when it is a terminal and not ``quiet``.

    Off a terminal every method does nothing. The bar is transient (``leave=False``):
    erased at ``close``, so the terminal keeps only what the command says itself.
    """

    def __init__(
        self,
        desc: str,
        *,
        total: float | None,
        unit: str,
        stream: TextIO | None = None,
        quiet: bool = False,
        bar_format: str | None = None,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = not quiet and on_terminal(self.stream)
        self._bar: Any = None
        if self.enabled:
            from tqdm import tqdm  # type: ignore[import-untyped]

            size = terminal_size(self.stream)
            self._bar = tqdm(
                desc=desc,
                total=total,
                unit=unit,
                file=self.stream,
                leave=False,
                ncols=size[0],
                nrows=size[1],
                mininterval=MIN_INTERVAL_S,
                bar_format=bar_format,
            )

    def to(self, n: float, *, total: float | None = None, postfix: str | None = None) -> None:
        """Move the bar to ``n`` done (in its unit), kept within [0, total]; ``total`` when it
        becomes known, ``postfix`` (what was just done) after the figures."""
        if self._bar is None:
            return
        if total is not None:
            self._bar.total = total
        limit = float("inf") if self._bar.total is None else float(self._bar.total)
        self.advance(max(0.0, min(n, limit)) - self._bar.n, postfix=postfix)

    def advance(self, n: float = 1, *, postfix: str | None = None) -> None:
        """``n`` more done; ``postfix`` (what was just done) after the figures."""
        if self._bar is None:
            return
        if postfix is not None:
            self._bar.set_postfix_str(postfix, refresh=False)
        self._bar.update(n)

    def stage(self, desc: str, total: float | None) -> None:
        """Start over at 0 of ``total`` for the next stage of the work, named ``desc``."""
        if self._bar is None:
            return
        self._bar.set_description_str(desc, refresh=False)
        self._bar.reset(total=total)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def counter(progress: Progress) -> Callable[[int, int, str], None]:
    """An ``on_done(n, total, label)`` callback (the matrix's, the cross-drive's) for a bar in
    runs: ``n`` of ``total`` done, the last run's label after the figures."""

    def done(n: int, total: int, label: str) -> None:
        progress.to(n, total=total, postfix=label)

    return done


def staged(progress: Progress, total: float) -> Callable[[str, float], None]:
    """A ``(stage, done)`` callback (the simulator's) for a bar that starts over, at 0 of
    ``total``, under each new stage's name."""
    current: list[str] = []

    def at(stage: str, done: float) -> None:
        if current != [stage]:
            current[:] = [stage]
            progress.stage(stage, total)
        progress.to(done)

    return at


class _AboveTheBar(io.TextIOBase):
    """A text stream that writes each whole line with ``tqdm.write``: the bar on the same
    terminal is cleared first and drawn again after, so a log line is never cut by a bar."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self._pending = ""

    def write(self, text: str) -> int:
        from tqdm import tqdm

        # print() writes the line and its newline in two calls: hold the text until the newline.
        *lines, self._pending = (self._pending + text).split("\n")
        for line in lines:
            tqdm.write(line, file=self._stream)
        return len(text)

    def flush(self) -> None:
        self._stream.flush()

    def isatty(self) -> bool:
        return on_terminal(self._stream)

    def writable(self) -> bool:
        return True


def log_stream(stream: TextIO | None = None) -> TextIO:
    """Where a command that draws bars logs: ``stream`` (default stderr) itself off a terminal,
    else a stream that puts each log line above the bar."""
    stream = stream if stream is not None else sys.stderr
    return cast(TextIO, _AboveTheBar(stream)) if on_terminal(stream) else stream
