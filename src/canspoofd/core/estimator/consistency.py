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

Latch, no snap-back: once an alarm is raised the estimator's filter takes no
fix and dead-reckons on CAN (the published reconstruction). Fixes are then
tested against a probation run, the filter as the alarm found it, which takes
each fix that passes every test and is surely within ``VOUCH_M`` of the car
(``learns``), and none other (canspoofd.core.estimator.ekf.Estimator). GPS
is trusted again only after ``clear_s`` seconds of such fixes *while the run
still vouches for the car*: its position test could still see an offset of
``VOUCH_M`` (its gate radius, sqrt(gate) times the 1-sigma of S, is under it)
and its heading is known to ``VOUCH_HEADING_RAD``. A fix is surely within
``VOUCH_M`` when its offset plus that radius is. A gate that has grown with
the covariance passes anything, so time spent with a run that no longer
vouches does not count toward clearing, and such a run is dropped for good: a
spoofer who jumps and then follows the true motion fails every test, teaches
the run nothing, and is never re-trusted by waiting (the EKF2/EKF3 reset
after a few seconds of rejections is how a slow spoofer takes over). A false
alarm's later fixes agree with the run and keep it tight, so it clears
however poor the car's dead reckoning. A receiver's step, an offset surely
under ``VOUCH_M`` (``_consider_step``), moves the run once per alarm. The
alert names the test furthest over its gate, and its statistic; the clearing
names the tests, the stretch, the offset and any step (``ClearReason``).

One thing ends an alarm without such a stretch: a CAN outage while latched (``outage_s``, longer
than the profile's ``can_timeout_s``) after which the run no longer vouches, or a step of the CAN
log's clock while latched, after which the pose starts again (``pose_restarted``). Nobody knows
how the car moved meanwhile, as at start-up, so GPS is trusted as at start-up, with ``cause``
``reconstruction_lost``. The spoofer writes the receiver, not the bus: this is no way
back for a jump that follows the true motion, which meets no outage.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache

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
    """The chi-square(dof) quantile at 1 - p_false."""
    return chi2_quantile(float(dof), p_false)


def chi2_quantile(dof: float, p_false: float) -> float:
    """The chi-square quantile at 1 - p_false for a real-valued dof (Satterthwaite's are real).

    Solves Q(dof / 2, x / 2) = p_false, Q the regularised upper incomplete gamma, by bisection on
    log Q; exact in closed form for 2 dof. Hand-written (about twenty lines) rather than
    scipy.special.gammainccinv: scipy would be the in-car daemon's largest dependency for one
    function.
    """
    if p_false <= 0.0:  # nothing is ever rejected: a drive known to be clean (noise_estimation)
        return math.inf
    if dof == 2.0:
        return -2.0 * math.log(p_false)
    target = math.log(p_false)
    lo, hi = 0.0, max(4.0 * dof, 10.0)
    while _log_upper_gamma(dof / 2.0, hi / 2.0) > target:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if _log_upper_gamma(dof / 2.0, mid / 2.0) > target:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


@lru_cache(maxsize=4096)
def _cached_quantile(dof: float, p_false: float) -> float:
    return chi2_quantile(dof, p_false)


def _log_upper_gamma(a: float, x: float) -> float:
    """log Q(a, x): the series for P below x = a + 1, Lentz's continued fraction above (where the
    far tail a gate lives keeps its precision)."""
    if x <= 0.0:
        return 0.0
    log_prefix = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > 1e-16 * abs(total):
            n += 1.0
            term *= x / n
            total += term
        p = math.exp(log_prefix) * total
        return math.log1p(-p) if p < 1.0 else -math.inf
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 1000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return log_prefix + math.log(h)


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
    # How long the innovations of a real car stay correlated (EstimatorConfig.innovation_tau_s):
    # the windows' gates hold their false-alarm rate under it (``window_gate``).
    correlation_s: float = 0.0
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
    hold_until: float = -math.inf  # no clearing before this time (the receiver's own alarm)
    # The latest fix, while latched, passed every test, surely within VOUCH_M, against a run that
    # vouches: the probation run may learn from it. ``vouched``: whether that run vouched at all.
    learns: bool = False
    vouched: bool = True
    # A receiver's step (``_consider_step``) for the estimator to take, once per alarm; its size,
    # for the clearing's reason.
    step: tuple[float, float] | None = None
    step_m: float | None = None
    # How long CAN fell silent while latched, until the next fix says whether the run still
    # vouches (``update``).
    outage_s: float | None = None
    # The pose started again while latched (the CAN log's clock stepped): the run that judged GPS
    # is gone and the filter starts from the fixes, so its first test ends the alarm (``update``).
    pose_restarted: bool = False

    def latch(self, test: str, statistic: float, gate: float) -> None:
        """An alarm raised on other evidence than these tests (the receiver's own flags)."""
        self.latched, self.test, self.statistic, self.gate = True, test, statistic, gate
        self._consistent_since = None
        self.learns, self.vouched = False, True
        self.step, self.step_m = None, None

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
                    total = sum(min(v, chi2_gate(d, self.p_false)) for _, v, d in hist)
                    out[f"{name}_window"] = (total, self.window_gate(hist))
        return out

    def window_gate(self, hist: deque[tuple[float, float, int]]) -> float:
        """The gate of a window's sum of NIS under innovations correlated as exp(-dt / tau).

        Satterthwaite: a sum of n chi-square(d) terms whose underlying residuals correlate as
        rho_ij has mean n d and variance 2 d sum_ij rho_ij^2, which c chi-square(nu) matches with
        c = sum rho^2 / n and nu = n^2 d / sum rho^2. White innovations (tau = 0) give c = 1 and
        nu = n d, the plain chi-square(n d).
        """
        dof = sum(d for _, _, d in hist)
        if self.correlation_s <= 0.0:
            return chi2_gate(dof, self.p_false)
        n, d = len(hist), dof / len(hist)
        times = [t for t, _, _ in hist]
        rho2 = sum(
            math.exp(-2.0 * abs(ti - tj) / self.correlation_s) for ti in times for tj in times
        )
        # nu to 3 decimals (a gate to about 1e-4 relative): the quantile is cached, not re-solved.
        return (rho2 / n) * _cached_quantile(round(n * n * d / rho2, 3), self.p_false)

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
                self.latch(name, value, gate)
                self._consider_step(a, stats)
                return Verdict.DETECTED
            # Over a gate, not yet confirmed: neither an alarm nor a fix to steer by.
            return Verdict.SUSPECT if over else Verdict.TRUSTED
        # The position test's own radius: the run's covariance with the receiver's noise and bias.
        radius_m = math.sqrt(chi2_gate(2, self.p_false)) * a.position_test_sigma_m
        vouches = self.vouched = radius_m <= VOUCH_M and a.heading_sigma_rad <= VOUCH_HEADING_RAD
        # This fix is surely within VOUCH_M of the car (its offset plus the radius is): only such
        # a fix may teach the run or count toward clearing. A jump of VOUCH_M whose residual the
        # run's own error brought under the gate is not, so it cannot pull the run its way.
        position = a.innovations.get("position")
        offset_m = (
            math.hypot(*position.residual)
            if position is not None and len(position.residual) == 2
            else 0.0
        )
        sure = offset_m + radius_m <= VOUCH_M
        self.learns = vouches and sure and not failed
        if failed and vouches:
            self._consider_step(a, stats)
        if not vouches:
            self.unvouched_fixes += 1
        outage_s, self.outage_s = self.outage_s, None
        lost = self.pose_restarted or (not vouches and outage_s is not None)
        if lost and a.time >= self.hold_until:
            # Nobody knows how the car moved while its bus was silent, or across its clock's
            # step, and nothing of the car is left to test GPS against: it is trusted as at
            # start-up, and says why (a filter started from the fixes since the alarm cannot
            # clear it as consistent: they are the ones in doubt).
            self.clear_reason = ClearReason(
                offset_m=offset_m if position is not None else None,
                reconstruction_sigma_m=a.position_test_sigma_m,
                vouch_sigma_m=VOUCH_M / math.sqrt(chi2_gate(2, self.p_false)),
                step_m=self.step_m,
                cause="reconstruction_lost",
                can_outage_s=outage_s,
            )
            self._release()
            return Verdict.CLEARED
        if failed or not vouches or not sure:
            self._consistent_since = None
            self._clear_tests.clear()
            self._clear_fixes = 0
            return Verdict.SPOOFED
        if self._consistent_since is None:
            self._consistent_since = a.time
        self._clear_tests.update(stats)
        self._clear_fixes += 1
        if a.time - self._consistent_since >= self.clear_s and a.time >= self.hold_until:
            position = a.innovations.get("position")
            self.clear_reason = ClearReason(
                tests=tuple(sorted(self._clear_tests)),
                consistent_s=a.time - self._consistent_since,
                fixes=self._clear_fixes,
                offset_m=math.hypot(*position.residual) if position is not None else None,
                reconstruction_sigma_m=a.position_test_sigma_m,
                vouch_sigma_m=VOUCH_M / math.sqrt(chi2_gate(2, self.p_false)),
                step_m=self.step_m,
            )
            self._release()
            return Verdict.CLEARED
        return Verdict.SPOOFED

    def _release(self) -> None:
        """The alarm ends: the windows start again on the fixes from here."""
        self.latched = self.pose_restarted = False
        self._history.clear()
        self._failing.clear()
        self._clear_tests.clear()
        self._clear_fixes = 0

    def _consider_step(self, a: Assessment, stats: dict[str, tuple[float, float]]) -> None:
        """A position offset surely under ``VOUCH_M`` is a step of the receiver, taken once per
        alarm: offset + sqrt(gate) * the position test's 1-sigma <= VOUCH_M, so a jump of
        VOUCH_M or more never is one. A real receiver's position steps by metres (the IDF
        logger's by 5-8 m, held); the run that judges the next fixes moves by it, and the windows
        start again (their sums were of the offset). Only the position test's own failure is a
        step: a window or a horizon over its gate is a drift, which a step would hide."""
        position = a.innovations.get("position")
        if self.step_m is not None or position is None:
            return
        value, gate = stats["position"]
        if value <= gate or len(position.residual) != 2:
            return
        dx_m, dy_m = position.residual
        offset_m = math.hypot(dx_m, dy_m)
        if offset_m + math.sqrt(gate) * a.position_test_sigma_m > VOUCH_M:
            return
        self.step, self.step_m = (dx_m, dy_m), offset_m
        self._history.clear()
        self._failing.clear()

    def reset_windows(self) -> None:
        """The estimator started again: old innovations belong to another filter."""
        self._history.clear()
        self._failing.clear()
