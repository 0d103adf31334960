"""Beyond the paper: independent consistency tests on the estimator's innovations, one verdict.

Every test is a normalised innovation squared (NIS) against the estimator's
own covariance, S = H P H^T + R, so it is chi-square distributed while GPS
tells the truth; each gate is the chi-square quantile at a false-alarm
probability of ``P_FALSE`` per test and fix (canspoofd.core.estimator.ekf):

- position: the fix against the filter, 2 degrees of freedom;
- speed: the receiver's speed against CAN's (freeze, stop, replay delay);
- course: the course over ground against the heading (turn the other way);
- horizon: the fix against the bank's dead reckoning from anchors 10-60 s
  old (a pull-off the filter followed); the gate is corrected for the runs
  it is the worst of;
- clock: the receiver's UTC step against the receive-time step (a time
  push), where both clocks are known (live);
- the windowed tests (``position_window``, ``speed_window``,
  ``course_window``): the sum of the last ``window_s`` seconds of one test's
  NIS, each sample at most its single-fix gate (a lone outlier is the
  single-fix test's to judge), chi-square with the summed degrees of freedom.
  A consistent filter's innovations are white (one per receiver correlation
  time), so a slow drift well under the single-fix gate adds up here.

A test must fail on ``confirm`` (2) fixes in a row to raise the alarm: a
real receiver's isolated outlier (the RAV4's u-blox speed has one) is not an
attack, and a spoofer's effect persists. The first failing fix is
``SUSPECT``: it does not update the estimator and is not passed on.

Latch, no snap-back: once an alarm is raised the estimator takes no fix and
dead-reckons on CAN. GPS is trusted again only after ``clear_s`` seconds in
which every test passes *and the reconstruction still vouches for the car*:
its position test could still see an offset of ``VOUCH_M`` (its gate radius,
sqrt(gate) times the position 1-sigma, is under it) and its heading is known
to ``VOUCH_HEADING_RAD``. A gate that has grown with the covariance passes
anything, so time spent with a reconstruction that no longer vouches does
not count toward clearing: a spoofer who jumps and then follows the true
motion is never re-trusted by waiting (the EKF2/EKF3 reset after a few
seconds of rejections is how a slow spoofer takes over). The alert names the
test furthest over its gate, and its statistic; the clearing names the tests,
the stretch and the offset (``ClearReason``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from statistics import NormalDist

from canspoofd.core.estimator.ekf import Assessment
from canspoofd.core.pipeline import Verdict
from canspoofd.model.events import ClearReason

P_FALSE = 1e-7
WINDOWED = ("position", "speed", "course")
# The smallest position offset the detector promises to see (a 30 m jump): a reconstruction
# vouches for GPS only while its position test could still tell that far apart.
VOUCH_M = 30.0
# Past this heading uncertainty the reconstruction's error is an arc its covariance does not
# describe (the bank's bound, canspoofd.core.estimator.ekf.BANK_MAX_HEADING_SIGMA_RAD).
VOUCH_HEADING_RAD = math.radians(5.0)


@lru_cache(maxsize=512)
def chi2_gate(dof: int, p_false: float) -> float:
    """The chi-square(dof) quantile at 1 - p_false: exact for 1 and 2 dof, Wilson-Hilferty above."""
    if (
        p_false <= 0.0
    ):  # nothing is ever rejected: a drive known to be clean (canspoofd.learn.noise_estimation)
        return math.inf
    if dof == 2:
        return -2.0 * math.log(p_false)
    z = NormalDist().inv_cdf(1.0 - p_false / (2.0 if dof == 1 else 1.0))
    if dof == 1:
        return z * z
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


@dataclass(slots=True)
class ConsistencyDetector:
    p_false: float = P_FALSE
    window_s: float = 10.0
    # One full window of consistency, against a reconstruction that vouches (VOUCH_M).
    clear_s: float = 10.0
    # Windows take one innovation per receiver correlation time, so their sums stay chi-square.
    spacing_s: float = 1.0
    # Fixes in a row a test must fail: real receivers have isolated outliers, spoofing persists.
    confirm: int = 2
    name: str = "consistency"
    threshold_m: float | None = None  # no fixed distance: the gates scale with the covariance
    test: str = ""
    statistic: float = 0.0
    gate: float = 0.0
    latched: bool = False
    last: dict[str, tuple[float, float]] = field(default_factory=dict)  # test -> (statistic, gate)
    _history: dict[str, deque[tuple[float, float, int]]] = field(default_factory=dict)
    _consistent_since: float | None = None
    _failing: dict[str, int] = field(default_factory=dict)
    # The clearing stretch so far: its tests and fixes; the last clearing's reason.
    _clear_tests: set[str] = field(default_factory=set)
    _clear_fixes: int = 0
    clear_reason: ClearReason = field(default_factory=ClearReason)
    # Fixes while latched at which the reconstruction no longer vouched for the car.
    unvouched_fixes: int = 0

    def statistics(self, a: Assessment) -> dict[str, tuple[float, float]]:
        """Each test's statistic and gate for this fix."""
        out: dict[str, tuple[float, float]] = {}
        for name, inn in a.innovations.items():
            out[name] = (inn.nis, chi2_gate(inn.dof, self.p_false / a.looks.get(name, 1)))
            if name in WINDOWED:
                hist = self._history.setdefault(name, deque())
                if hist and a.time - hist[-1][0] < self.spacing_s - 1e-3:
                    continue
                hist.append((a.time, inn.nis, inn.dof))
                while hist and hist[0][0] <= a.time - self.window_s:
                    hist.popleft()
                if len(hist) >= 2:
                    # Each sample counts at most its single-fix gate: what is over it is the
                    # single-fix test's to judge (and to confirm, or not), and would otherwise fail
                    # the window for window_s on its own. A drift's samples are all under it.
                    dof = sum(d for _, _, d in hist)
                    total = sum(min(v, chi2_gate(d, self.p_false)) for _, v, d in hist)
                    out[f"{name}_window"] = (total, chi2_gate(dof, self.p_false))
        return out

    def update(self, a: Assessment) -> Verdict:
        stats = self.last = self.statistics(a)
        over = {k for k, (value, gate) in stats.items() if value > gate}
        # "In a row" counts the fixes a test had a statistic on: a window takes one sample per
        # correlation time, so the fixes between (at 2-20 Hz) neither fail nor clear it.
        before = self._failing
        self._failing = {k: n for k, n in before.items() if k not in stats}
        self._failing.update({k: before.get(k, 0) + 1 for k in over})
        confirmed = [k for k in over if self._failing[k] >= self.confirm]
        failed = bool(confirmed) if not self.latched else bool(over)
        if failed:
            name = max(confirmed or over, key=lambda k: stats[k][0] / stats[k][1])
            value, gate = stats[name]
        if not self.latched:
            if failed:
                self.latched, self.test, self.statistic, self.gate = True, name, value, gate
                self._consistent_since = None
                return Verdict.DETECTED
            # Over a gate, not yet confirmed: neither an alarm nor a fix to steer by.
            return Verdict.SUSPECT if over else Verdict.TRUSTED
        radius_m = math.sqrt(chi2_gate(2, self.p_false)) * a.position_sigma_m
        vouches = radius_m <= VOUCH_M and a.heading_sigma_rad <= VOUCH_HEADING_RAD
        if not vouches:
            self.unvouched_fixes += 1
        if failed or not vouches:
            self._consistent_since = None
            self._clear_tests.clear()
            self._clear_fixes = 0
            return Verdict.SPOOFED
        if self._consistent_since is None:
            self._consistent_since = a.time
        self._clear_tests.update(stats)
        self._clear_fixes += 1
        if a.time - self._consistent_since >= self.clear_s:
            position = a.innovations.get("position")
            self.clear_reason = ClearReason(
                tests=tuple(sorted(self._clear_tests)),
                consistent_s=a.time - self._consistent_since,
                fixes=self._clear_fixes,
                offset_m=math.hypot(*position.residual) if position is not None else None,
                reconstruction_sigma_m=a.position_sigma_m,
                vouch_sigma_m=VOUCH_M / math.sqrt(chi2_gate(2, self.p_false)),
            )
            self.latched = False
            self._history.clear()
            self._failing.clear()
            self._clear_tests.clear()
            self._clear_fixes = 0
            return Verdict.CLEARED
        return Verdict.SPOOFED

    def reset_windows(self) -> None:
        """The estimator started again: old innovations belong to another filter."""
        self._history.clear()
        self._failing.clear()
