"""How finely the car's steering signal really resolves the wheel: measured from the signal.

A DBC gives a signal's scale (0.15 deg/bit on VW's LWI_01), not what the sensor behind it
resolves: a logger's or a gateway's steering can move in steps many bits wide (the IDF car's in
3.7 deg steps). Between steps the reading holds a level while the wheel may be anywhere within
half a step of it, and that error persists for as long as the level holds: in a long motorway
bend, 1.85 deg of wheel at a 15:1 ratio is 0.7 deg/s of yaw at 30 m/s. The estimator must know
it, or its covariance is too small and every dead-reckoned run parts from GPS.

The signal shows its resolution where it dwells: a level held for ``DWELL_SAMPLES`` samples or
more. The step between successive distinct dwell levels is one resolution step (or a few, when
the wheel moves fast); the median of the last ``STEPS_KEPT`` such steps is the resolution. The
car's own bus vouches for it: nothing the receiver says moves it.
"""

from __future__ import annotations

import math
import statistics
from collections import deque

DWELL_SAMPLES = 5
STEPS_KEPT = 101
# A level change of more than this is the wheel moving, not a step of the sensor.
MAX_STEP_RAD = math.radians(20.0)
MIN_STEPS = 9


class ResolutionMeter:
    """Streaming: feed every steering reading; ``sigma_rad`` is the quantisation's 1-sigma."""

    def __init__(self) -> None:
        self._value: float | None = None
        self._run = 0
        self._level: float | None = None  # the latest dwell level
        self._steps: deque[float] = deque(maxlen=STEPS_KEPT)
        self._resolution_rad = 0.0

    def feed(self, steering_wheel_rad: float) -> None:
        if steering_wheel_rad == self._value:
            self._run += 1
            if self._run == DWELL_SAMPLES:
                self._dwelt(steering_wheel_rad)
            return
        self._value, self._run = steering_wheel_rad, 1

    def _dwelt(self, level: float) -> None:
        if self._level is not None:
            step = abs(level - self._level)
            if 0.0 < step <= MAX_STEP_RAD:
                self._steps.append(step)
                if len(self._steps) >= MIN_STEPS:
                    self._resolution_rad = statistics.median(self._steps)
        self._level = level

    @property
    def resolution_rad(self) -> float:
        """The measured step, 0 until ``MIN_STEPS`` level changes were seen."""
        return self._resolution_rad

    @property
    def sigma_rad(self) -> float:
        """A reading's error within its step, uniform: step / sqrt(12)."""
        return self._resolution_rad / math.sqrt(12.0)
