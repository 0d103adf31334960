"""The estimator: closed-form motion, its Jacobian, and what GPS teaches it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from canspoofd.core.estimator.ekf import (
    BANK_MAX_HEADING_SIGMA_RAD,
    BANK_MIN_AGE_S,
    QZ,
    RESOLUTION_TAU_S,
    REVERSE_TAU_S,
    TH,
    B,
    DeadReckoner,
    Estimator,
    G,
    GpsMeasurement,
    K,
    X,
    Y,
    initial_covariance,
    initial_state,
    log_det,
    major_sigma,
    nis,
)
from canspoofd.core.kinematics import KinematicModel
from canspoofd.model.profile import EstimatorConfig

CFG = EstimatorConfig()
MODEL = KinematicModel(wheelbase_m=2.7, steering_ratio=12.4)


def drive(
    run: DeadReckoner,
    speed_mps: float,
    wheel_rad: float,
    seconds: float,
    t0: float = 0.0,
    step_s: float = 0.01,
) -> float:
    n = round(seconds / step_s)
    for i in range(1, n + 1):
        t = t0 + i * step_s
        run.set_speed(t, speed_mps)
        run.set_steering(t, wheel_rad)
    return t0 + n * step_s


def reckoner(
    heading: float = 0.0, state=None, speed_mps: float = 0.0, wheel_rad: float = 0.0
) -> DeadReckoner:
    s = initial_state(0.0, 0.0, heading) if state is None else state
    run = DeadReckoner(MODEL, CFG, s, initial_covariance(CFG, math.radians(1.0)), 0.0)
    run.set_speed(0.0, speed_mps)
    run.set_steering(0.0, wheel_rad)
    return run


def test_straight_line_goes_v_t_and_the_along_track_variance_grows_with_the_scale_prior():
    run = reckoner(heading=math.radians(30.0), speed_mps=10.0)
    drive(run, 10.0, 0.0, 20.0)
    run.flush()
    assert (run.s[X], run.s[Y]) == pytest.approx(
        (200.0 * math.cos(math.radians(30)), 200.0 * math.sin(math.radians(30))), abs=1e-6
    )
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    along = np.array([c, s]) @ run.P[:2, :2] @ np.array([c, s])
    across = np.array([-s, c]) @ run.P[:2, :2] @ np.array([-s, c])
    # At least the speed scale's 3 % of 200 m along, and the 1 deg heading's share across.
    assert along >= (CFG.speed_scale_sigma * 200.0) ** 2
    assert across >= (math.radians(1.0) * 200.0) ** 2


def test_constant_steering_drives_the_circle_of_radius_l_over_tan_phi():
    wheel, v = math.radians(90.0), 5.0
    run = reckoner(speed_mps=v, wheel_rad=wheel)
    radius = 2.7 / math.tan(wheel / 12.4)
    rate = v * math.sin(wheel / 12.4) / 2.7
    # Half a lap from the origin heading east: the far side of the circle centred at (0, R).
    drive(run, v, wheel, math.pi / rate, step_s=0.001)
    assert run.s[TH] == pytest.approx(math.pi, abs=1e-3)
    assert (run.s[X], run.s[Y]) == pytest.approx((0.0, 2.0 * radius), abs=0.05)
    drive(run, v, wheel, math.pi / rate, t0=math.pi / rate, step_s=0.001)
    assert math.hypot(run.s[X], run.s[Y]) < 0.05


@pytest.mark.parametrize("index, eps", [(TH, 1e-6), (B, 1e-7), (K, 1e-7), (G, 1e-7)])
def test_the_carried_jacobian_is_the_derivative_of_the_euler_map(index, eps):
    """F from the sensitivities against a finite difference of the nominal state after 1 s."""
    base = initial_state(0.0, 0.0, 0.3)
    base[B] = math.radians(0.5)

    def end(state):
        run = reckoner(state=state.copy())
        run.set_speed(0.0, 12.0)
        run.set_steering(0.0, math.radians(40.0))
        run.advance(0.2)
        return run

    a = end(base)
    sx, sy, st = list(a._sx), list(a._sy), list(a._st)
    bumped = base.copy()
    bumped[index] += eps
    b = end(bumped)
    col = {TH: 0, B: 1, K: 2, G: 3}[index]
    assert (b.s[X] - a.s[X]) / eps == pytest.approx(sx[col], rel=1e-3, abs=1e-5)
    assert (b.s[Y] - a.s[Y]) / eps == pytest.approx(sy[col], rel=1e-3, abs=1e-5)
    assert (b.s[TH] - a.s[TH]) / eps == pytest.approx(st[col], rel=1e-3, abs=1e-5)


def straight_fixes(
    est: Estimator,
    *,
    offset_rad: float,
    seconds: float,
    v: float = 15.0,
    latency_s: float = 0.0,
    rng=None,
):
    """A car going east at v with its steering sensor reading offset_rad; GPS at 5 Hz,
    noise-free."""
    nis = []
    t, next_fix, last_fix = 0.0, 0.2, None
    while t < seconds:
        t = round(t + 0.01, 6)
        est.feed_speed(t, v)
        est.feed_steering(t, offset_rad)
        if t >= next_fix - 1e-9:
            x = v * (t - latency_s)
            noise = rng.normal(0.0, 0.4, 2) if rng is not None else (0.0, 0.0)
            m = GpsMeasurement(t, x + noise[0], noise[1], v, 90.0, 1.0, 0.2 if last_fix else 0.0)
            a = est.assess(m)
            if a is not None:
                nis.append(a.innovations["position"].nis)
                est.accept(t)
            last_fix, next_fix = t, next_fix + 0.2
    return nis


def test_a_steering_offset_is_learned_from_gps_on_a_straight_road():
    est = Estimator(MODEL, CFG)
    straight_fixes(est, offset_rad=math.radians(1.0), seconds=120.0)
    assert math.degrees(est.filter.s[B]) == pytest.approx(1.0, abs=0.1)
    assert abs(est.filter.s[TH]) < math.radians(0.2)


def test_innovations_are_consistent_on_clean_noisy_gps():
    """Mean NIS of a consistent filter is its dof (2) or less: the gates then mean what they say."""
    est = Estimator(MODEL, CFG)
    nis = straight_fixes(est, offset_rad=0.0, seconds=120.0, rng=np.random.default_rng(3))
    assert 0.5 < float(np.mean(nis[25:])) < 2.5


def test_latency_is_walked_back():
    late = replace(CFG, gps_latency_s=0.2)
    on_time, compensated = Estimator(MODEL, CFG), Estimator(MODEL, late)
    straight_fixes(on_time, offset_rad=0.0, seconds=20.0, latency_s=0.2)
    straight_fixes(compensated, offset_rad=0.0, seconds=20.0, latency_s=0.2)
    # At constant speed a latency looks like an offset: the filter told of none puts the car where
    # it was 0.2 s ago (3 m behind at 15 m/s); the one told of it puts the car where it is.
    assert on_time.filter.s[X] == pytest.approx(15.0 * 20.0 - 3.0, abs=0.3)
    assert compensated.filter.s[X] == pytest.approx(15.0 * 20.0, abs=0.3)


def test_without_gps_the_covariance_only_grows():
    est = Estimator(MODEL, CFG)
    straight_fixes(est, offset_rad=0.0, seconds=10.0)
    before = np.trace(est.filter.P[:2, :2])
    t = est.filter.time
    for i in range(1, 3001):
        est.feed_speed(t + i * 0.01, 15.0)
        est.feed_steering(t + i * 0.01, 0.0)
    est.filter.flush()
    assert np.trace(est.filter.P[:2, :2]) > before


def test_a_restart_keeps_what_was_learned_but_not_how_well_the_latency_was_known():
    """After a CAN outage the car is the same, but a re-created bus may stamp its frames
    differently."""
    from canspoofd.core.estimator.ekf import CALIBRATION, LAT

    est = Estimator(MODEL, CFG)
    straight_fixes(est, offset_rad=math.radians(1.0), seconds=120.0)
    learned, cov = (
        est.filter.s[CALIBRATION].copy(),
        est.filter.P[np.ix_(CALIBRATION, CALIBRATION)].copy(),
    )
    assert cov[CALIBRATION.index(LAT), CALIBRATION.index(LAT)] < 0.5 * CFG.gps_latency_sigma_s**2
    est.reset()
    values, kept = est._learned
    assert np.array_equal(values, learned)
    lat = CALIBRATION.index(LAT)
    assert kept[lat, lat] == pytest.approx(CFG.gps_latency_sigma_s**2)
    assert not kept[lat, :lat].any() and not kept[lat, lat + 1 :].any()
    others = [i for i in range(len(CALIBRATION)) if i != lat]
    assert np.array_equal(kept[np.ix_(others, others)], cov[np.ix_(others, others)])


def _only_quantisation(sigma_rad: float) -> tuple[DeadReckoner, float]:
    """A run whose only uncertainty is the steering reading's quantisation error (sigma_rad), at
    20 m/s straight ahead; and that error's yaw rate per wheel-radian there."""
    cfg = replace(
        CFG,
        offset_sigma_deg=0.0,
        gain_sigma=0.0,
        speed_scale_sigma=0.0,
        yaw_model_rel=0.0,
        steering_sigma_deg=0.0,
        speed_sigma_mps=0.0,
        slip_m2_per_m=0.0,
        offset_walk_rad2_per_s=0.0,
        scale_walk_per_s=0.0,
        gain_walk_per_s=0.0,
        gps_latency_sigma_s=0.0,
    )
    P = initial_covariance(cfg, 0.0)
    P[QZ, QZ] = sigma_rad**2
    run = DeadReckoner(MODEL, cfg, initial_state(0.0, 0.0, 0.0), P, 0.0)
    run.resolution_sigma_rad = sigma_rad
    run.set_speed(0.0, 20.0)
    run.set_steering(0.0, 0.0)
    h = 1e-6
    yaw_per_wheel_rad = 20.0 * (MODEL.motion(h)[1] - MODEL.motion(-h)[1]) / (2 * h)
    return run, yaw_per_wheel_rad


@pytest.mark.parametrize("seconds", [1.0, 3.0])
def test_a_held_quantisation_error_grows_the_heading_as_a_line_not_a_random_walk(seconds):
    """Within its 10 s correlation time the reading's error is held: the heading's 1-sigma is
    yaw-per-wheel * sigma * t (to within the decay's few per cent), where a random walk of the
    same long-run rate gives sqrt(2 tau / t) times as much (4.5x at 1 s)."""
    sigma = math.radians(3.7) / math.sqrt(12.0)
    run, a = _only_quantisation(sigma)
    drive(run, 20.0, 0.0, seconds)
    run.flush()
    held = a * sigma * seconds
    assert math.sqrt(run.P[TH, TH]) == pytest.approx(held, rel=0.1)
    assert math.sqrt(run.P[TH, TH]) < 0.6 * a * sigma * math.sqrt(2 * RESOLUTION_TAU_S * seconds)


def _gauss_markov_integral_variance(rate_sigma: float, tau_s: float, seconds: float) -> float:
    """Var of the integral over ``seconds`` of an error with sigma ``rate_sigma``, correlated as
    exp(-dt / tau), started stationary: 2 (sigma tau)^2 (t / tau - 1 + exp(-t / tau))."""
    return 2.0 * (rate_sigma * tau_s) ** 2 * (seconds / tau_s - 1.0 + math.exp(-seconds / tau_s))


@pytest.mark.parametrize("seconds", [0.5, 3.0, 12.0])
def test_the_heading_variance_is_the_gauss_markov_integral(seconds):
    sigma = math.radians(3.7) / math.sqrt(12.0)
    run, a = _only_quantisation(sigma)
    drive(run, 20.0, 0.0, seconds)
    run.flush()
    exact = _gauss_markov_integral_variance(a * sigma, RESOLUTION_TAU_S, seconds)
    assert run.P[TH, TH] == pytest.approx(exact, rel=0.01)


def test_over_many_correlation_times_the_quantisation_error_averages_out():
    """Gauss-Markov: the heading variance tends to 2 tau (a sigma)^2 t, the random-walk limit."""
    sigma = math.radians(3.7) / math.sqrt(12.0)
    run, a = _only_quantisation(sigma)
    seconds = 30.0 * RESOLUTION_TAU_S
    drive(run, 20.0, 0.0, seconds, step_s=0.05)
    run.flush()
    limit = 2.0 * RESOLUTION_TAU_S * (a * sigma) ** 2 * seconds
    assert run.P[TH, TH] == pytest.approx(limit, rel=0.05)
    exact = _gauss_markov_integral_variance(a * sigma, RESOLUTION_TAU_S, seconds)
    assert run.P[TH, TH] == pytest.approx(exact, rel=0.01)


def test_the_quantisation_error_is_considered_never_estimated():
    """A fix updates the run: QZ's value stays 0 (the motion terms stay keyed by reading), its
    variance does not shrink, and P stays symmetric."""
    sigma = math.radians(3.7) / math.sqrt(12.0)
    run, _ = _only_quantisation(sigma)
    drive(run, 20.0, 0.0, 2.0)
    run.flush()
    before = run.P[QZ, QZ]
    H = np.zeros((2, run.P.shape[0]))
    H[0, X] = H[1, Y] = 1.0
    run.update(np.array([0.0, 3.0]), H, np.eye(2))
    assert run.s[QZ] == 0.0
    assert run.P[QZ, QZ] == pytest.approx(before)
    assert np.allclose(run.P, run.P.T)
    assert np.all(np.linalg.eigvalsh(run.P) > -1e-12)


def test_the_closed_forms_of_a_2x2_covariance_match_lapack():
    rng = np.random.default_rng(11)
    for _ in range(200):
        A = rng.normal(size=(2, 2)) * rng.uniform(0.01, 100.0)
        S = A @ A.T + np.eye(2) * rng.uniform(1e-3, 10.0)  # positive definite, any aspect
        r = rng.normal(size=2) * rng.uniform(0.1, 100.0)
        assert nis(r, S) == pytest.approx(float(r @ np.linalg.solve(S, r)), rel=1e-9)
        assert log_det(S) == pytest.approx(float(np.linalg.slogdet(S)[1]), rel=1e-9, abs=1e-9)
        assert major_sigma(S) == pytest.approx(
            math.sqrt(float(np.linalg.eigvalsh(S)[-1])), rel=1e-9
        )
    # Larger ones take the general path.
    S3 = np.diag([1.0, 4.0, 9.0])
    assert nis(np.ones(3), S3) == pytest.approx(1 + 1 / 4 + 1 / 9)
    assert log_det(S3) == pytest.approx(math.log(36.0))


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 135.0])
def test_a_fix_stamped_off_its_epoch_widens_r_along_the_car_only(heading_deg):
    """R = white I + (sigma_t v)^2 u u^T, u the car's direction of travel and v its CAN speed."""
    heading = math.radians(heading_deg)
    plain, timed = (
        DeadReckoner(MODEL, cfg, initial_state(0.0, 0.0, heading), initial_covariance(cfg, 0.0), 0)
        for cfg in (CFG, replace(CFG, gps_time_sigma_s=0.1))
    )
    for run in (plain, timed):
        run.set_speed(0.0, 30.0)
        run.set_steering(0.0, 0.0)
    m = GpsMeasurement(0.0, 1.0, 1.0, None, None, None, 1.0)
    u = np.array([math.cos(heading), math.sin(heading)])
    extra = timed.position_innovation(m)[2] - plain.position_innovation(m)[2]
    assert extra == pytest.approx((0.1 * 30.0) ** 2 * np.outer(u, u), abs=1e-9)


def test_a_held_speed_goes_stale_across_a_gap_at_the_cars_acceleration():
    """Eight seconds with no speed sample at 10 m/s, the same speed either side: the car may have
    braked and sped up again, accel T^2 / 4 along the track, which the two samples cannot show."""
    cfg = replace(CFG, speed_sigma_mps=0.0, slip_m2_per_m=0.0, speed_scale_sigma=0.0)
    gapped, steady = (
        DeadReckoner(MODEL, cfg, initial_state(0.0, 0.0, 0.0), initial_covariance(cfg, 0.0), 0.0)
        for _ in range(2)
    )
    for run in (gapped, steady):
        run.set_speed(0.0, 10.0)
        run.set_steering(0.0, 0.0)
    steady_t = drive(steady, 10.0, 0.0, 8.0, step_s=0.02)
    gapped.set_speed(8.0, 10.0)
    assert steady_t == pytest.approx(8.0)
    for run in (gapped, steady):
        run.flush()  # right after the long step: the hold terms must not wait for the next one
    bridge = cfg.accel_sigma_mps2 * 8.0**2 / 4.0
    assert gapped.P[X, X] - steady.P[X, X] == pytest.approx(bridge**2, rel=0.01)


def _reversing_pair(speed_mps: float, wheel_rad: float, seconds: float) -> tuple[np.ndarray, ...]:
    """P after ``seconds`` at ``speed_mps`` and ``wheel_rad``: the speed unsigned (the default),
    and signed (``reverse_max_mps`` 0)."""
    out = []
    for reverse_max in (CFG.reverse_max_mps, 0.0):
        cfg = replace(CFG, reverse_max_mps=reverse_max)
        run = DeadReckoner(
            MODEL, cfg, initial_state(0.0, 0.0, 0.0), initial_covariance(cfg, 0.0), 0.0
        )
        run.set_speed(0.0, speed_mps)
        run.set_steering(0.0, wheel_rad)
        drive(run, speed_mps, wheel_rad, seconds)
        run.flush()
        out.append(run.P)
    return tuple(out)


def test_below_the_reverse_speed_the_car_may_be_going_the_other_way():
    """An unsigned wheel speed at 1.5 m/s, straight: reversing would put the car 2 v further back
    each second, so the along-track variance grows by (2 v)^2 tau per second; across, nothing."""
    unsigned, signed = _reversing_pair(1.5, 0.0, 2.0)
    assert unsigned[X, X] - signed[X, X] == pytest.approx(
        (2.0 * 1.5) ** 2 * REVERSE_TAU_S * 2.0, rel=1e-6
    )
    assert unsigned[Y, Y] == pytest.approx(signed[Y, Y], rel=1e-9)


def test_reversing_at_full_lock_turns_the_other_way_too():
    """At full lock the yaw rate would have the other sign: the heading variance grows by
    (2 yaw rate)^2 tau per second."""
    wheel_rad = math.radians(450.0)
    unsigned, signed = _reversing_pair(1.5, wheel_rad, 2.0)
    yaw_rate = 1.5 * MODEL.motion(wheel_rad)[1]  # radians turned per metre, times v
    assert unsigned[TH, TH] - signed[TH, TH] == pytest.approx(
        (2.0 * yaw_rate) ** 2 * REVERSE_TAU_S * 2.0, rel=1e-3
    )


def test_above_the_reverse_speed_nothing_changes():
    unsigned, signed = _reversing_pair(CFG.reverse_max_mps + 0.5, math.radians(90.0), 5.0)
    assert np.array_equal(unsigned, signed)


def test_a_car_that_has_not_stopped_is_not_reversing():
    """Slowing from 10 to 1.5 m/s in a queue without a standstill: the car cannot have changed
    direction, so the crawl adds nothing; after a stop, the same crawl does."""
    cfg = CFG
    runs = []
    for stop_mps in (1.0, 0.0):
        run = DeadReckoner(
            MODEL, cfg, initial_state(0.0, 0.0, 0.0), initial_covariance(cfg, 0.0), 0.0
        )
        run.set_steering(0.0, 0.0)
        t = drive(run, 10.0, 0.0, 1.0)
        t = drive(run, stop_mps, 0.0, 1.0, t0=t)
        run.flush()
        before = run.P[X, X]
        drive(run, 1.5, 0.0, 2.0, t0=t)
        run.flush()
        runs.append(run.P[X, X] - before)
    rolling, stopped = runs
    assert stopped - rolling == pytest.approx((2.0 * 1.5) ** 2 * REVERSE_TAU_S * 2.0, rel=0.01)


@pytest.mark.parametrize("keep", [False, True])
def test_a_run_past_the_heading_cap_is_dropped_for_good_unless_kept(keep):
    """A bank run whose heading sigma passes BANK_MAX_HEADING_SIGMA_RAD at a fix is not tested;
    in detection it is dropped there, and does not come back when its heading variance falls,
    while the spawning clock goes on; the noise estimate's bank keeps it."""
    est = Estimator(MODEL, CFG, keep_untested_runs=keep)
    straight_fixes(est, offset_rad=0.0, seconds=35.0)
    t = est.filter.time + 0.2
    assessed = [
        run for run, born in zip(est.bank, est._spawned, strict=True) if t - born >= BANK_MIN_AGE_S
    ]
    assert len(assessed) >= 2
    oldest = assessed[0]
    oldest.P[TH, TH] = (1.5 * BANK_MAX_HEADING_SIGMA_RAD) ** 2
    a = est.assess(GpsMeasurement(t, 15.0 * t, 0.0, 15.0, 90.0, 1.0, 0.2))
    # The run is assessed at this fix either way (its innovation is in the assessment), but not
    # tested: the horizon test is the other runs'.
    assert a is not None and len(a.bank) == len(assessed)
    assert a.looks["horizon"] == len(assessed) - 1
    assert (oldest in est.bank) is keep
    est.accept(t)
    oldest.P[TH, TH] = 0.0  # were it still in the bank, it would be tested again
    spawned = list(est._spawned)
    for i in range(1, 1201):  # 12 s more of the same road, a fix every 0.2 s
        now = round(t + i * 0.01, 6)
        est.feed_speed(now, 15.0)
        est.feed_steering(now, 0.0)
        if i % 20 == 0:
            fix = GpsMeasurement(now, 15.0 * now, 0.0, 15.0, 90.0, 1.0, 0.2)
            if est.assess(fix) is not None:
                est.accept(now)
    assert (oldest in est.bank) is keep
    assert est._spawned[-1] > spawned[-1]
