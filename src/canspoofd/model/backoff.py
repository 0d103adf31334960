"""How long to wait between attempts to re-open something that failed: a bus, a port, a broker.

A value, not a loop: the sources' supervisor and the MQTT sink each run their own attempts.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Backoff:
    """Waits between re-open attempts: ``min(initial_s * factor**attempt, max_s)``."""

    initial_s: float = 0.5
    max_s: float = 10.0
    factor: float = 2.0

    def delay_s(self, attempt: int) -> float:
        """The wait before re-open attempt ``attempt`` (0-based)."""
        return min(self.initial_s * self.factor**attempt, self.max_s)


DEFAULT_BACKOFF = Backoff()
