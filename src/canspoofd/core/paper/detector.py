"""The paper's detector: a fixed distance threshold over consecutive fixes.

Edge Computing based GPS Spoofing Detection Methods: alarm when the distance
between the GPS fix and the reconstruction exceeds 15 m for 10 consecutive
fixes (Method I) or for one fix (Method II). Once alarmed, GPS stays
distrusted until ``clear_consecutive`` fixes in a row are back under the
threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from canspoofd.core.pipeline import Verdict
from canspoofd.model.events import ClearReason


@dataclass(frozen=True, slots=True)
class Evidence:
    """What one fix says against the re-anchored reconstruction: all the paper's rule looks at."""

    time: float
    distance_m: float


@dataclass(slots=True)
class PaperDetector:
    threshold_m: float = 15.0
    consecutive: int = 10
    clear_consecutive: int = 10
    name: str = "paper"
    test: str = "distance"
    statistic: float = 0.0  # the distance that raised the alarm
    gate: float = 0.0
    _over: int = 0
    _under: int = 0
    _under_since: float = 0.0
    latched: bool = False
    clear_reason: ClearReason = field(default_factory=ClearReason)
    hold_until: float = -math.inf  # no clearing before this time (the receiver's own alarm)
    # How long CAN fell silent while latched: the re-anchored track is then a guess.
    outage_s: float | None = None

    def latch(self, test: str, statistic: float, gate: float) -> None:
        """An alarm raised on other evidence than this rule's (the receiver's own flags)."""
        self.latched, self._under, self.test, self.statistic, self.gate = (
            True,
            0,
            test,
            statistic,
            gate,
        )

    def update(self, ev: Evidence) -> Verdict:
        over = ev.distance_m > self.threshold_m
        if not self.latched:
            self._over = self._over + 1 if over else 0
            if self._over >= self.consecutive:
                self.latch("distance", ev.distance_m, self.threshold_m)
                return Verdict.DETECTED
            return Verdict.SUSPECT if over else Verdict.TRUSTED
        outage_s, self.outage_s = self.outage_s, None
        if outage_s is not None and ev.time >= self.hold_until:
            # The track held its last CAN values through the silence (the profile's
            # can_timeout_s): it no longer says where the car is, so GPS starts it again.
            self.latched, self._over, self._under = False, 0, 0
            self.clear_reason = ClearReason(
                offset_m=ev.distance_m, cause="reconstruction_lost", can_outage_s=outage_s
            )
            return Verdict.CLEARED
        self._under = 0 if over else self._under + 1
        if self._under == 1:
            self._under_since = ev.time
        if self._under >= self.clear_consecutive and ev.time >= self.hold_until:
            self.latched, self._over = False, 0
            self.clear_reason = ClearReason(
                tests=(self.test,),
                consistent_s=ev.time - self._under_since,
                fixes=self._under,
                offset_m=ev.distance_m,
            )
            return Verdict.CLEARED
        return Verdict.SPOOFED
