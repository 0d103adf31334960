"""structlog set-up: JSON lines for journald live, key=value on stderr offline."""

from __future__ import annotations

import logging
import sys
from typing import TextIO

import structlog


def configure(*, json: bool, stream: TextIO | None = None, level: int = logging.INFO) -> None:
    # JSON: a traceback as the "exception" string (the renderer alone writes "exc_info": true and
    # loses it); the console renderer formats exc_info itself.
    renderers: list[structlog.types.Processor] = (
        [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
        if json
        else [structlog.dev.ConsoleRenderer(colors=False)]
    )
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            *renderers,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=stream or sys.stderr),
        cache_logger_on_first_use=False,
    )


def get_logger(name: str, **context: object) -> structlog.typing.FilteringBoundLogger:
    """The one logger factory: every line carries ``logger=name`` and the given context."""
    logger: structlog.typing.FilteringBoundLogger = structlog.get_logger(name).bind(
        logger=name, **context
    )
    return logger


# How much of a rejected input's text a log line shows: enough to recognise it, never a flood.
DETAIL_CHARS = 80


def printable(text: str, limit: int = DETAIL_CHARS) -> str:
    """``text`` with every character outside printable ASCII escaped as Python writes it (\\x11,
    \\ufffd) and cut to ``limit`` characters: bytes from a wrong baud rate stay one legible line."""
    escaped = "".join(c if " " <= c <= "~" else ascii(c)[1:-1] for c in text[:limit])
    return escaped if len(escaped) <= limit and len(text) <= limit else escaped[:limit] + "..."


class RejectLogger:
    """Logs the first rejections of each kind, then every power of ten, so floods stay readable.

    The detail is ``printable``: whatever the input held, the log line is short and plain ASCII.
    """

    def __init__(
        self, logger: structlog.typing.FilteringBoundLogger, *, quiet: tuple[str, ...] = ()
    ) -> None:
        self._log = logger
        self._quiet = set(quiet)

    def __call__(self, source: str, reason: str, detail: str, count: int) -> None:
        if f"{source}_{reason}" in self._quiet:
            return
        if worth_logging(count):
            self._log.warning(
                "input_rejected",
                source=source,
                reason=reason,
                detail=printable(detail),
                count=count,
            )


def worth_logging(count: int) -> bool:
    """The 1st, 2nd and 3rd of a kind, then each power of ten: floods stay readable, none hidden."""
    if count <= 3:
        return True
    while count >= 10 and count % 10 == 0:
        count //= 10
    return count == 1
