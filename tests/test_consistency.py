import math
import random

import pytest

from canspoofd.core.estimator.consistency import VOUCH_M, ConsistencyDetector, chi2_gate
from canspoofd.core.estimator.ekf import Assessment, Innovation
from canspoofd.core.pipeline import Verdict


def fix(
    t, *, position=None, speed=None, course=None, horizon=None, looks=1, sigma_m=0.5, heading=0.01
):
    """An assessment whose NIS values are drawn from their chi-square laws unless given."""
    rng = random.Random(int(t * 1000))
    inn = {
        "position": Innovation(
            position if position is not None else rng.expovariate(0.5), 2, (), 0.0
        ),
        "speed": Innovation(speed if speed is not None else rng.gauss(0, 1) ** 2, 1, (), 0.0),
        "course": Innovation(course if course is not None else rng.gauss(0, 1) ** 2, 1, (), 0.0),
    }
    looks_by = dict.fromkeys(inn, 1)
    if horizon is not None:
        inn["horizon"] = Innovation(horizon, 2, (), 0.0)
        looks_by["horizon"] = looks
    return Assessment(
        t,
        0.0,
        0.0,
        0.0,
        inn,
        looks_by,
        position_sigma_m=sigma_m,
        heading_sigma_rad=heading,
        position_test_sigma_m=sigma_m,
    )


def test_gates_are_the_chi_square_quantiles():
    assert math.exp(-chi2_gate(2, 1e-7) / 2) == pytest.approx(1e-7)
    assert math.sqrt(chi2_gate(1, 1e-7)) == pytest.approx(5.33, abs=0.01)
    # Wilson-Hilferty against the tabulated chi-square(20) 0.999 quantile, 45.31.
    assert chi2_gate(20, 1e-3) == pytest.approx(45.31, rel=0.01)


def test_a_consistent_stream_passes():
    det = ConsistencyDetector(spacing_s=1.0)
    assert all(det.update(fix(k * 0.2)) is Verdict.TRUSTED for k in range(3000))


def test_one_outlier_is_not_an_attack_two_in_a_row_are():
    det = ConsistencyDetector()
    for k in range(10):
        det.update(fix(k * 0.2))
    # The first failing fix is held back (suspect), not an alarm.
    assert det.update(fix(2.0, speed=40.0)) is Verdict.SUSPECT
    assert det.update(fix(2.2)) is Verdict.TRUSTED
    assert det.update(fix(2.4, position=80.0)) is Verdict.SUSPECT
    assert det.update(fix(2.6, position=80.0)) is Verdict.DETECTED
    assert det.test == "position" and det.statistic == 80.0


def test_a_small_persistent_bias_is_caught_by_the_window_only():
    det = ConsistencyDetector(spacing_s=1.0, window_s=10.0)
    verdicts = []
    for k in range(60):
        # NIS 12 per fix: under the single-fix gate (32.2), ten of them far over chi-square(20)'s.
        verdicts.append(det.update(fix(float(k), position=12.0)))
        if verdicts[-1] is Verdict.DETECTED:
            break
    assert verdicts[-1] is Verdict.DETECTED and det.test == "position_window"
    assert chi2_gate(2, 1e-7) > 12.0


def test_the_horizon_gate_is_corrected_for_the_runs_it_is_the_worst_of():
    one, five = ConsistencyDetector(), ConsistencyDetector()
    one.update(fix(0.0, horizon=33.0, looks=1))
    five.update(fix(0.0, horizon=33.0, looks=5))
    assert one.last["horizon"][1] < 33.0 < five.last["horizon"][1]


def test_latched_until_thirty_seconds_of_consistency():
    det = ConsistencyDetector(clear_s=30.0)
    det.update(fix(0.0, position=100.0))
    det.update(fix(0.2, position=100.0))
    assert det.latched
    # Consistent again, but one bad fix at 20 s restarts the clock (and stays in its window 10 s).
    verdicts = [
        (0.2 * k, det.update(fix(0.2 * k, position=100.0 if k == 100 else None)))
        for k in range(2, 400)
    ]
    cleared = [t for t, v in verdicts if v is Verdict.CLEARED]
    assert (
        len(cleared) == 1
        and 20.0 + 30.0 <= cleared[0] <= 20.0 + 10.0 + 30.0 + 0.2
        and not det.latched
    )


@pytest.mark.parametrize("rate_hz", [1.0, 2.0, 5.0, 10.0, 20.0])
def test_the_window_catches_a_small_persistent_bias_at_any_fix_rate(rate_hz):
    """The window takes one sample a second; the fixes between neither fail it nor clear it."""
    det = ConsistencyDetector(spacing_s=1.0, window_s=10.0)
    verdicts = []
    for k in range(int(60 * rate_hz)):
        verdicts.append(det.update(fix(k / rate_hz, position=12.0)))
        if verdicts[-1] is Verdict.DETECTED:
            break
    assert verdicts[-1] is Verdict.DETECTED and det.test == "position_window"
    # Ten samples of NIS 12 cross chi-square(20)'s gate at the 5th-8th second, whatever the rate.
    assert len(verdicts) / rate_hz < 12.0


def test_a_window_failure_between_samples_is_not_confirmed_by_an_unrelated_one():
    det = ConsistencyDetector(spacing_s=1.0, window_s=10.0, confirm=2)
    for k in range(50):
        det.update(fix(k * 0.2))
    det.reset_windows()
    # One failing position fix, then clean ones: a single outlier stays an outlier.
    assert det.update(fix(10.0, position=80.0)) is Verdict.SUSPECT
    assert all(det.update(fix(10.0 + 0.2 * k)) is Verdict.TRUSTED for k in range(1, 20))


def _latched(det):
    det.update(fix(0.0, position=100.0))
    det.update(fix(0.2, position=100.0))
    assert det.latched


@pytest.mark.parametrize(
    "sigma_m,heading", [(VOUCH_M / math.sqrt(chi2_gate(2, 1e-7)) * 1.05, 0.01), (1.0, 0.1)]
)
def test_a_reconstruction_that_no_longer_vouches_never_clears(sigma_m, heading):
    """A gate grown with the covariance passes anything: waiting must not re-trust GPS."""
    det = ConsistencyDetector(clear_s=10.0)
    _latched(det)
    verdicts = [det.update(fix(0.2 * k, sigma_m=sigma_m, heading=heading)) for k in range(2, 2000)]
    assert Verdict.CLEARED not in verdicts and det.latched
    assert det.unvouched_fixes == len(verdicts)


def test_a_can_outage_ends_an_alarm_whose_run_no_longer_vouches_after_it():
    """The bus fell silent while latched and the run no longer vouches at the next fix: nobody
    knows how the car moved, so GPS is trusted as at start-up, and the reason says so."""
    det = ConsistencyDetector(clear_s=10.0)
    _latched(det)
    det.outage_s = 7.0
    assert det.update(fix(8.0, sigma_m=20.0)) is Verdict.CLEARED and not det.latched
    reason = det.clear_reason
    assert reason.cause == "reconstruction_lost" and reason.can_outage_s == 7.0
    assert reason.tests == () and reason.fixes == 0 and reason.reconstruction_sigma_m == 20.0
    assert det.outage_s is None
    # The windows start again: the next fixes are judged as at start-up, and a jump still fails.
    assert det.update(fix(9.0, position=100.0)) is Verdict.SUSPECT
    assert det.update(fix(10.0, position=100.0)) is Verdict.DETECTED


def test_an_outage_the_run_vouches_through_leaves_the_alarm_and_is_spent():
    det = ConsistencyDetector(clear_s=10.0)
    _latched(det)
    det.outage_s = 3.0
    assert det.update(fix(4.0, position=100.0, sigma_m=1.0)) is Verdict.SPOOFED
    assert det.outage_s is None
    # Growing later, with no outage, is waiting: it never clears.
    verdicts = [det.update(fix(4.0 + 0.2 * k, sigma_m=20.0)) for k in range(1, 500)]
    assert Verdict.CLEARED not in verdicts and det.latched


def test_an_outage_does_not_end_the_receivers_own_alarm():
    det = ConsistencyDetector(clear_s=10.0)
    det.latch("receiver", 3.0, 2.0)
    det.hold_until = 20.0
    det.outage_s = 7.0
    assert det.update(fix(8.0, sigma_m=20.0)) is Verdict.SPOOFED and det.latched


def test_a_pose_restarted_while_latched_ends_the_alarm_at_the_first_test_even_if_it_vouches():
    """The bus's clock stepped: the filter started again from the fixes in doubt, so a tight,
    agreeing first test is no evidence; the alarm ends as lost, after the receiver's own hold."""
    det = ConsistencyDetector(clear_s=10.0)
    _latched(det)
    det.hold_until = 5.0
    det.pose_restarted = True
    assert det.update(fix(4.0, sigma_m=1.0)) is Verdict.SPOOFED and det.pose_restarted
    assert det.update(fix(6.0, sigma_m=1.0)) is Verdict.CLEARED and not det.latched
    reason = det.clear_reason
    assert reason.cause == "reconstruction_lost" and reason.can_outage_s is None
    assert not det.pose_restarted


def test_a_clearing_says_which_tests_passed_for_how_long_and_how_far_apart():
    det = ConsistencyDetector(clear_s=10.0)
    _latched(det)
    # Ten seconds of a reconstruction that no longer vouches count for nothing ...
    for k in range(2, 52):
        assert det.update(fix(0.2 * k, sigma_m=20.0)) is Verdict.SPOOFED
    # ... then it vouches again (a fresh start, say): ten seconds of consistency clear.
    verdicts = [(0.2 * k, det.update(fix(0.2 * k, sigma_m=2.0))) for k in range(52, 200)]
    cleared = [t for t, v in verdicts if v is Verdict.CLEARED]
    assert cleared and 10.4 + 10.0 - 1e-9 <= cleared[0] <= 10.4 + 10.2 + 1e-9
    reason = det.clear_reason
    assert reason.consistent_s >= 10.0 and reason.fixes == 51
    assert {"position", "speed", "course", "position_window"} <= set(reason.tests)
    assert reason.reconstruction_sigma_m == 2.0
    assert reason.vouch_sigma_m == pytest.approx(VOUCH_M / math.sqrt(chi2_gate(2, 1e-7)))


def test_white_innovations_keep_the_plain_window_gate():
    from collections import deque

    det = ConsistencyDetector(correlation_s=0.0)
    hist = deque((float(k), 1.0, 2) for k in range(10))
    assert det.window_gate(hist) == chi2_gate(20, det.p_false)


def test_fully_correlated_innovations_make_the_window_one_sample_counted_n_times():
    from collections import deque

    det = ConsistencyDetector(correlation_s=1e9)
    hist = deque((float(k), 1.0, 2) for k in range(10))
    assert det.window_gate(hist) == pytest.approx(10 * chi2_gate(2, det.p_false), rel=1e-3)


@pytest.mark.parametrize("tau_s", [2.0, 5.0])
def test_the_window_gate_holds_its_rate_under_correlated_innovations(tau_s):
    """Monte Carlo: AR(1) residuals correlated as exp(-dt / tau), sampled once a second, summed
    over a 10 s window of 2-dof NIS. At p = 1e-2 the Satterthwaite gate's exceedance stays near p;
    the white gate's is several times p."""
    from collections import deque

    import numpy as np

    p, n, trials = 1e-2, 10, 200_000
    rng = np.random.default_rng(11)
    a = math.exp(-1.0 / tau_s)
    z = np.empty((trials, n, 2))
    z[:, 0] = rng.standard_normal((trials, 2))
    for k in range(1, n):
        z[:, k] = a * z[:, k - 1] + math.sqrt(1 - a * a) * rng.standard_normal((trials, 2))
    sums = (z**2).sum(axis=(1, 2))
    hist = deque((float(k), 1.0, 2) for k in range(n))
    correlated = ConsistencyDetector(p_false=p, correlation_s=tau_s).window_gate(hist)
    white = ConsistencyDetector(p_false=p, correlation_s=0.0).window_gate(hist)
    assert 0.6 * p <= float(np.mean(sums > correlated)) <= 1.6 * p
    assert float(np.mean(sums > white)) > 3.0 * p


def _offset(t: float, dx_m: float, dy_m: float, test_sigma_m: float) -> Assessment:
    """A fix (dx, dy) off the run, against a position test of 1-sigma ``test_sigma_m``."""
    nis = (dx_m * dx_m + dy_m * dy_m) / test_sigma_m**2
    inn = {"position": Innovation(nis, 2, (dx_m, dy_m), 0.0)}
    return Assessment(
        t,
        0.0,
        0.0,
        0.0,
        inn,
        {"position": 1},
        position_sigma_m=test_sigma_m,
        heading_sigma_rad=0.01,
        position_test_sigma_m=test_sigma_m,
    )


@pytest.mark.parametrize(
    "offset_m, sigma_m, is_step",
    [
        (8.0, 1.0, True),
        (20.0, 1.5, True),
        (22.0, 1.5, False),
        (30.0, 0.5, False),
        (45.0, 1.0, False),
    ],
)
def test_a_step_is_an_offset_surely_under_the_smallest_promised_jump(offset_m, sigma_m, is_step):
    """offset + sqrt(gate) sigma <= 30 m: 20 m at 1.5 m is one (28.5 m), 22 m is not (30.5 m), and
    30 m never is, however tight the test."""
    det = ConsistencyDetector()
    dx, dy = offset_m * 0.6, offset_m * 0.8
    assert det.update(_offset(0.0, dx, dy, sigma_m)) is Verdict.SUSPECT
    assert det.update(_offset(1.0, dx, dy, sigma_m)) is Verdict.DETECTED
    if is_step:
        assert det.step == pytest.approx((dx, dy)) and det.step_m == pytest.approx(offset_m)
    else:
        assert det.step is None and det.step_m is None
        # Nor on any later fix of the alarm.
        for k in range(2, 30):
            det.update(_offset(float(k), dx, dy, sigma_m))
            assert det.step is None


def test_one_step_per_alarm_and_none_for_a_window_alone():
    det = ConsistencyDetector()
    det.update(_offset(0.0, 6.0, 8.0, 1.5))
    det.update(_offset(1.0, 6.0, 8.0, 1.5))
    assert det.step_m == pytest.approx(10.0)
    det.step = None  # the estimator took it
    # A second offset within the same alarm is not a second step: steps do not walk the run.
    det.update(_offset(2.0, 12.0, 16.0, 1.5))
    assert det.step is None and det.step_m == pytest.approx(10.0)
    # A window over its gate, every fix under its own: a drift, which no step may hide.
    drift = ConsistencyDetector(window_s=10.0)
    for k in range(40):
        drift.update(_offset(float(k), 0.0, 3.0 * 1.5, 1.5))
    assert drift.latched and drift.test == "position_window"
    assert drift.step is None
