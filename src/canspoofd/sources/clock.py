"""The live shell's clock: receive stamps on one time scale that never steps.

The system's wall clock steps: NTP corrects it, and a car's RTC is often wrong
until the first sync after boot. A stamp taken from it would move a CAN frame
or an NMEA line seconds into the past or the future, which the core can only
read as a time push, a delay or a bus outage. So live inputs are stamped with
``ReceiveClock.now()``: the monotonic clock, shifted once at start so that it
reads as UNIX seconds. A wall-clock step after start moves nothing; the shift
to UTC is kept apart (``ReceiveClock.wall_offset_s``) for whoever needs it.

The core never reads a clock (it is driven by the stamps it is given); only the
live shell holds one, and tests or the soak pass a clock of their own.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def monotonic(self) -> float:
        """Seconds that never step (CLOCK_MONOTONIC)."""
        ...

    def wall(self) -> float:
        """UNIX seconds (CLOCK_REALTIME), which may step."""
        ...


class SystemClock:
    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()


class ReceiveClock:
    """UNIX-like seconds from the monotonic clock: ``monotonic() + (wall - monotonic) at start``."""

    def __init__(self, clock: Clock | None = None) -> None:
        self.clock: Clock = clock or SystemClock()
        self._shift_s = self.clock.wall() - self.clock.monotonic()

    def now(self) -> float:
        return self.clock.monotonic() + self._shift_s

    def from_monotonic(self, monotonic_s: float) -> float:
        return monotonic_s + self._shift_s

    @property
    def wall_offset_s(self) -> float:
        """How far the wall clock has stepped since start (0 while it has not)."""
        return self.clock.wall() - self.now()
