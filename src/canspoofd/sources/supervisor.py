"""One reconnect loop for the live inputs: serve a link until it fails, re-open it with backoff.

The CAN bus and the GPS serial port fail the same way (an adapter unplugged, a
link set down, a pty whose other side closed) and recover the same way: the
failed link is closed and opened again, with waits that grow from
``Backoff.initial_s`` by ``factor`` up to ``max_s`` so that a missing device
costs a log line every ``max_s`` seconds, not a busy loop. The backoff starts
again from the short wait only once input flows (``Supervisor.progressed``), so
a link that opens but fails at once keeps backing off instead of flapping.

A ``probe`` (the CAN link's state in sysfs) may cut a wait short: the waits
space out failing attempts, but must not leave the detector blind for seconds
after the link is back. Cancelling ``run`` stops the loop wherever it waits.

Each outage is logged as ``<kind>_down``, each failed attempt as
``<kind>_reopen_failed`` and the recovery as ``<kind>_up``; ``failures`` and
``reconnects`` count them for the daemon's summary.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Mapping
from enum import StrEnum
from typing import Literal, NoReturn, Protocol

from structlog.typing import FilteringBoundLogger

from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff

Sleep = Callable[[float], Awaitable[None]]
LinkProbe = Callable[[], bool]  # True when the link looks usable (exists and is up)
SourceKind = Literal["can", "gps", "daemon"]  # "daemon": the bridge's alert socket

PROBE_PERIOD_S = 0.25


class SourceState(StrEnum):
    """Where a live input is: ``up`` serving, ``down`` re-opening, ``finished`` (a file ran out)."""

    CLOSED = "closed"
    UP = "up"
    DOWN = "down"
    FINISHED = "finished"


class Link(Protocol):
    """What a supervised input does; the supervisor decides when."""

    async def serve(self) -> BaseException:
        """Deliver input until the link fails; return what it failed with."""
        ...

    async def drop(self) -> None:
        """Release the failed link; never raises."""
        ...

    def reopen(self) -> Mapping[str, object]:
        """Open the link again; fields for the ``<kind>_up`` line. Raises while it cannot."""
        ...


def errno_of(exc: BaseException) -> int | None:
    """The OS error number in ``exc`` (python-can keeps it as ``error_code``, or in the cause)."""
    code = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
    if code is None and exc.__cause__ is not None:
        code = getattr(exc.__cause__, "errno", None)
    return code if isinstance(code, int) else None


class Supervisor:
    """Serves one link and re-opens it after each failure, counting ``failures``, ``reconnects``."""

    def __init__(
        self,
        kind: SourceKind,
        link: Link,
        log: FilteringBoundLogger,
        *,
        retry_on: tuple[type[Exception], ...],
        backoff: Backoff = DEFAULT_BACKOFF,
        sleep: Sleep = asyncio.sleep,
        probe: LinkProbe | None = None,
    ) -> None:
        self.kind = kind
        self.backoff = backoff
        self.probe = probe
        self.state = SourceState.CLOSED
        self.failures = 0
        self.reconnects = 0
        self._link = link
        self._log = log
        self._retry_on = retry_on
        self._sleep = sleep
        self._attempt = 0

    def progressed(self) -> None:
        """Input arrived: the next outage starts again from the shortest wait."""
        self._attempt = 0

    async def run(self) -> NoReturn:
        """Serve, and after each failure drop the link and re-open it; runs until cancelled."""
        while True:
            exc = await self._link.serve()
            self.failures += 1
            self.state = SourceState.DOWN
            down_since = time.monotonic()
            self._log.warning(
                f"{self.kind}_down", error=str(exc) or type(exc).__name__, errno=errno_of(exc)
            )
            await self._link.drop()
            await self._reopen(down_since)

    async def _reopen(self, down_since: float) -> None:
        while True:
            delay = self.backoff.delay_s(self._attempt)
            self._attempt += 1
            await self._wait(delay)
            try:
                fields = self._link.reopen()
            except self._retry_on as exc:
                self._log.info(
                    f"{self.kind}_reopen_failed",
                    attempt=self._attempt,
                    error=str(exc),
                    errno=errno_of(exc),
                    next_retry_s=self.backoff.delay_s(self._attempt),
                )
                continue
            self.state = SourceState.UP
            self.reconnects += 1
            self._log.warning(
                f"{self.kind}_up",
                attempts=self._attempt,
                down_s=round(time.monotonic() - down_since, 3),
                **fields,
            )
            return

    async def _wait(self, delay_s: float) -> None:
        """Sleep ``delay_s``, or less if the probe sees the link coming (back) up meanwhile."""
        if self.probe is None or self.probe():
            await self._sleep(delay_s)  # up already: the open itself failed, so back off fully
            return
        waited = 0.0
        while waited < delay_s:
            step = min(PROBE_PERIOD_S, delay_s - waited)
            await self._sleep(step)
            waited += step
            if self.probe():
                return
