"""Repeated fixes: a receiver that prints more often than it computes repeats its position.

A 10 Hz output of a 1 Hz navigation engine prints each position for ten epochs, the time
advancing. A fix identical in position to the one before, less than the receiver's update
period after that position first appeared, is the same solution printed again: no new
evidence, and testing it against a car that moved on meanwhile would be a false alarm (at
30 m/s a position 0.9 s old is 27 m behind). The detectors do not see it. A repeat that
lasts longer than the update period is a receiver that stopped computing, or a spoofer's
freeze: from there each repeat is tested like any fix.

The update period is not the receiver's to claim: it is learned from what the receiver did
while trusted, as the median of the latest ``UPDATE_SAMPLES`` intervals between position
changes (each from one change to the next: a log or an outage may begin mid-period), and
only where that is clearly longer than its output interval (a receiver that does not repeat
has none, and a repeat from it is always tested). Until ``MIN_UPDATE_SAMPLES`` are in, a
repeat is skipped for the longest window, since the filter may start testing sooner (at 30
m/s the first fixes of a 10 Hz output of a 1 Hz engine are 30 m apart). The window, the
period plus half an output interval for the stamps' jitter, is bounded by
``MAX_REPEAT_WINDOW_S``: receivers compute a position at 1 Hz or faster, so a spoofer who
shaped the trusted fixes can hide a freeze for at most 1.1 s, which the tests of the
following fixes then see.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

from canspoofd.model.samples import GpsFix

# The slowest navigation solution a receiver computes (1 Hz), and the jitter of live receive
# stamps around it (a 9600-baud epoch takes ~0.15 s to arrive): the longest a repeat is skipped.
MAX_UPDATE_PERIOD_S = 1.0
STAMP_MARGIN_S = 0.1
MAX_REPEAT_WINDOW_S = MAX_UPDATE_PERIOD_S + STAMP_MARGIN_S
# Intervals the median is taken over: a few seconds of a 1 Hz engine, odd for a true median.
UPDATE_SAMPLES = 9
# Intervals between changes needed before any repeat is skipped.
MIN_UPDATE_SAMPLES = 3
# The update period must be this many output intervals before the receiver counts as repeating:
# a receiver printing each solution once has a ratio of 1, one that repeats 2 or more.
REPEATING_RATIO = 1.5


@dataclass(slots=True)
class RepeatFilter:
    """Which fixes are the receiver's last solution printed again within its update period."""

    _position: tuple[float, float] | None = None
    _since: float = -math.inf  # when the current position first appeared
    _since_change: bool = (
        False  # ... and whether that was a change seen (not the first fix, or a gap's)
    )
    _last_time: float = -math.inf  # the latest fix's time
    _last_news: float | None = None  # the latest fix that was evidence
    _changes: deque[float] = field(default_factory=lambda: deque(maxlen=UPDATE_SAMPLES))
    _outputs: deque[float] = field(default_factory=lambda: deque(maxlen=UPDATE_SAMPLES))

    @property
    def learned(self) -> bool:
        return len(self._changes) >= MIN_UPDATE_SAMPLES and bool(self._outputs)

    @property
    def update_period_s(self) -> float | None:
        """The receiver's learned update period; None while unknown, or where it does not repeat."""
        if not self.learned:
            return None
        period = statistics.median(self._changes)
        return period if period > REPEATING_RATIO * statistics.median(self._outputs) else None

    @property
    def window_s(self) -> float:
        """How long after a position first appears a repeat of it is skipped: the update period
        and half an output interval, at most ``MAX_REPEAT_WINDOW_S`` (that until learned); 0 for
        a receiver seen not to repeat."""
        if not self.learned:
            return MAX_REPEAT_WINDOW_S
        period = self.update_period_s
        if period is None:
            return 0.0
        return min(period + 0.5 * statistics.median(self._outputs), MAX_REPEAT_WINDOW_S)

    def feed(self, fix: GpsFix, *, trusted: bool) -> float | None:
        """None for a repeat within the update period (no evidence); for any other fix, the
        interval since the previous one that was evidence (0 for the first).

        ``trusted``: GPS is trusted as this fix arrives, so what the receiver does teaches the
        update period.
        """
        position = (fix.lat_deg, fix.lon_deg)
        output_s = fix.time - self._last_time
        advanced = output_s > 0.0
        if trusted and advanced and output_s <= MAX_REPEAT_WINDOW_S:
            self._outputs.append(output_s)
        self._last_time = max(self._last_time, fix.time)
        if position == self._position:
            if advanced and fix.time - self._since < self.window_s:
                return None
        else:
            change_s = fix.time - self._since
            if trusted and self._since_change and 0.0 < change_s <= MAX_REPEAT_WINDOW_S:
                self._changes.append(change_s)
            # A change after silence may be a position computed before the receiver spoke again.
            self._since_change = self._position is not None and output_s <= MAX_REPEAT_WINDOW_S
            self._position, self._since = position, fix.time
        interval_s = 0.0 if self._last_news is None else fix.time - self._last_news
        self._last_news = fix.time
        return interval_s
