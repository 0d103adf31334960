"""One integrity state for GPS, after MAVLink's ``GPS_SPOOFING_STATE``, with hysteresis.

The engine observes a condition after every fix and clock step; this monitor turns the stream of
conditions into states that do not flap:

- ``UNKNOWN``: nothing to judge GPS by (no fix tested since the pose last started, GPS lost, or no
  fresh CAN);
- ``OK``: the latest tested fix agreed with the car;
- ``SUSPECT``: a fix failed a test, or its receiver did not vouch for it, but no alarm is latched;
- ``MITIGATED``: an alarm is latched and the reconstruction is there to publish in GPS's place;
- ``DETECTED``: an alarm is latched and there is no reconstruction to publish (no fresh CAN).

The hysteresis, by severity ``OK < UNKNOWN < SUSPECT < MITIGATED < DETECTED``: a move to a more
severe state is taken at once (an alarm never waits), a move to a less severe one only once the
calmer condition has held for ``hold_s`` of input time. PX4 holds its spoof flag 1 s before it
trips or clears, hence the default. The detector's own clear rule (``spoofing_cleared``) has
already held its fixes for many seconds, so a latched state gives way at once to the unlatched
condition the clearing fix shows; DETECTED becomes MITIGATED only after ``hold_s``.

``mavlink`` is the ``GPS_SPOOFING_STATE`` value: UNKNOWN 0, OK 1, MITIGATED 2, DETECTED 3.
SUSPECT, which MAVLink has not, is OK (1) there: suspicion alone is not a detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from canspoofd.model.events import IntegrityReason, IntegrityState, IntegrityStateName

HOLD_S = 1.0

SEVERITY: dict[IntegrityStateName, int] = {
    "OK": 0,
    "UNKNOWN": 1,
    "SUSPECT": 2,
    "MITIGATED": 3,
    "DETECTED": 4,
}
MAVLINK: dict[IntegrityStateName, int] = {
    "UNKNOWN": 0,
    "OK": 1,
    "SUSPECT": 1,
    "MITIGATED": 2,
    "DETECTED": 3,
}
LATCHED: frozenset[IntegrityStateName] = frozenset({"MITIGATED", "DETECTED"})


@dataclass(frozen=True, slots=True)
class Condition:
    """What the engine saw at one input: the state it calls for, and why."""

    state: IntegrityStateName
    reason: IntegrityReason


class IntegrityMonitor:
    """Conditions in, one ``IntegrityState`` event per change of state out."""

    def __init__(self, hold_s: float = HOLD_S) -> None:
        self.hold_s = hold_s
        self.state: IntegrityStateName = "UNKNOWN"
        # Since when the conditions seen have all been calmer than the state (-inf: they are not).
        self._calm_since = -math.inf
        self._worst_calm: Condition | None = None

    def observe(self, time: float, condition: Condition) -> IntegrityState | None:
        if condition.state == self.state:
            self._calm_since, self._worst_calm = -math.inf, None
            return None
        cleared = self.state in LATCHED and condition.state not in LATCHED
        if SEVERITY[condition.state] > SEVERITY[self.state] or cleared:
            return self._enter(time, condition)
        if self._calm_since == -math.inf:
            self._calm_since = time
        # Of a calm stretch the state taken is the most severe of its conditions: never calmer
        # than anything the stretch saw.
        if (
            self._worst_calm is None
            or SEVERITY[condition.state] >= SEVERITY[self._worst_calm.state]
        ):
            self._worst_calm = condition
        if time - self._calm_since >= self.hold_s:
            return self._enter(time, self._worst_calm)
        return None

    def _enter(self, time: float, condition: Condition) -> IntegrityState:
        previous, self.state = self.state, condition.state
        self._calm_since, self._worst_calm = -math.inf, None
        return IntegrityState(
            time=time,
            state=condition.state,
            previous=previous,
            mavlink=MAVLINK[condition.state],
            reason=condition.reason,
        )
