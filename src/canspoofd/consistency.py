"""Beyond the paper: independent consistency tests on each fix, fused into one verdict.

Each test compares what GPS claims with what CAN says, normalised by the
noise both should have, and fires at a false-alarm probability per fix of
``P_FALSE`` (at 5 Hz, 18,000 fixes an hour: about 0.002 false alarms an hour
per test if the noise model holds):

- position: the normalised innovation squared, NIS = |r|^2 / sigma^2 with
  sigma^2 = gps^2 + (dead reckoning)^2, is chi-square with 2 degrees of
  freedom; gate at -2 ln(P_FALSE).
- speed: GNSS speed against CAN speed, averaged over the last few fixes and
  z-scored (white noise averages down, a scale error does not); a frozen or
  replayed receiver reports the wrong speed at once.
- course: GNSS course over ground against the reconstructed heading, only
  above walking pace where the course means something (the car turns right,
  the spoofed GPS turns left: the courses part within a second or two).

The noise figures are a consumer receiver's (about 1.5 m per axis, 0.3 m/s,
from the simulator's and u-blox's published figures) and dead reckoning's
growth with distance (bench/lag_sweep.py). Once an alarm is raised it
latches: GPS is trusted again only after ``clear_s`` seconds in which every
test passes, so a spoofer cannot pull the estimate back by waiting (the
snap-back of EKF2/EKF3 after a few seconds of rejections).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from statistics import NormalDist

from canspoofd.detector import Evidence, Verdict
from canspoofd.geo import course_to_heading_rad, wrap_pi

P_FALSE = 1e-7
GPS_SIGMA_M = 1.5  # per axis, HDOP 1
GPS_SPEED_SIGMA_MPS = 0.3
SPEED_SCALE_SIGMA = 0.02  # the CAN speed's scale uncertainty (tyre wear, calibration)
DR_SIGMA_PER_M = 0.05  # dead-reckoning growth per metre since the anchor (5 %)
DR_SIGMA_FLOOR_M = 0.5
HEADING_SIGMA_RAD = math.radians(3.0)
COURSE_MIN_SPEED_MPS = 5.0
RUN = 5  # fixes averaged by the speed and course tests


def chi2_2dof_gate(p_false: float) -> float:
    """Chi-square with 2 degrees of freedom has survival exp(-x / 2)."""
    return -2.0 * math.log(p_false)


def normal_gate(p_false: float) -> float:
    return NormalDist().inv_cdf(1.0 - p_false / 2.0)


def _run_z(residuals: deque[float], white_sigma: float, bias_sigma: float) -> float:
    """|mean| over its own sigma: white noise averages down over the run, a bias does not."""
    n = len(residuals)
    return abs(sum(residuals) / n) / math.sqrt(white_sigma ** 2 / n + bias_sigma ** 2)


@dataclass(slots=True)
class ConsistencyDetector:
    p_false: float = P_FALSE
    clear_s: float = 30.0
    name: str = "consistency"
    threshold_m: float | None = None  # no fixed distance: the gate scales with the noise
    test: str = ""
    statistic: float = 0.0
    latched: bool = False
    _speed: deque[float] = field(default_factory=lambda: deque(maxlen=RUN))
    _course: deque[float] = field(default_factory=lambda: deque(maxlen=RUN))
    _consistent_since: float | None = None
    _nis_gate: float = 0.0
    _z_gate: float = 0.0

    def __post_init__(self) -> None:
        self._nis_gate = chi2_2dof_gate(self.p_false)
        self._z_gate = normal_gate(self.p_false)

    def statistics(self, ev: Evidence) -> dict[str, tuple[float, float]]:
        """Each test's statistic and gate for this fix."""
        out: dict[str, tuple[float, float]] = {}
        gps_var = (GPS_SIGMA_M * max(ev.hdop or 1.0, 1.0)) ** 2
        dr_sigma = DR_SIGMA_FLOOR_M + DR_SIGMA_PER_M * max(ev.horizon_m, 0.0)
        # Both axes of the residual: |r|^2 over the per-axis variance is chi-square(2).
        out["position"] = (ev.distance_m ** 2 / (gps_var + dr_sigma ** 2), self._nis_gate)
        if ev.gps_speed_mps is not None:
            self._speed.append(ev.gps_speed_mps - ev.can_speed_mps)
            if len(self._speed) == RUN:
                out["speed"] = (_run_z(self._speed, GPS_SPEED_SIGMA_MPS, SPEED_SCALE_SIGMA * ev.can_speed_mps),
                                self._z_gate)
        if ev.gps_course_deg is not None and min(ev.can_speed_mps, ev.gps_speed_mps or 0.0) > COURSE_MIN_SPEED_MPS:
            self._course.append(wrap_pi(course_to_heading_rad(ev.gps_course_deg) - ev.predicted_heading_rad))
            # A course is a velocity's direction over part of an epoch (or, on receivers that derive it,
            # the bearing from the last fix): in a turn it lags the heading by up to half an epoch.
            lag = abs(ev.yaw_rate_rps) * ev.fix_interval_s / 2.0
            if len(self._course) == RUN:
                out["course"] = (_run_z(self._course, GPS_SPEED_SIGMA_MPS / ev.can_speed_mps,
                                        math.hypot(HEADING_SIGMA_RAD, lag)), self._z_gate)
        else:
            self._course.clear()
        return out

    def update(self, ev: Evidence) -> Verdict:
        stats = self.statistics(ev)
        # The test furthest over its gate is the one an alert names.
        name, (value, gate) = max(stats.items(), key=lambda kv: kv[1][0] / kv[1][1])
        failed = value > gate
        if not self.latched:
            if failed:
                self.latched, self.test, self.statistic = True, name, value
                self._consistent_since = None
                return Verdict.DETECTED
            return Verdict.TRUSTED
        if failed:
            self._consistent_since = None
            return Verdict.SPOOFED
        self._consistent_since = ev.time if self._consistent_since is None else self._consistent_since
        if ev.time - self._consistent_since >= self.clear_s:
            self.latched = False
            self._speed.clear()
            self._course.clear()
            return Verdict.CLEARED
        return Verdict.SPOOFED
