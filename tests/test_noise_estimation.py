"""Noise figures by maximum likelihood: the estimate follows a known receiver noise, and the shipped
Ford figures are what the estimate gives on its drive (real data; skipped when absent)."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest

from canspoofd.learn import noise_estimation
from canspoofd.learn.noise_estimation import (
    FIGURES,
    SEARCH_CAN_PERIOD_S,
    TURNING_STEP_S,
    Likelihood,
    estimate_noise,
    held_at,
    likelihood,
    one_per_correlation_time,
    turning_stretch,
)
from canspoofd.model.profile import EstimatorConfig, load_profile
from canspoofd.model.samples import GpsFix, SpeedSample, SteeringSample
from canspoofd.offline.replay import Drive, load_drive
from canspoofd.sim.receiver import GPS_BIAS_SIGMA_M, GPS_WHITE_SIGMA_M
from canspoofd.sim.simulate import SimConfig, simulate, write_drive
from conftest import FORD, PROFILES, RAV4, require_shared_data


@pytest.fixture(scope="module")
def profile():
    return load_profile(PROFILES / "demo.toml")


@pytest.fixture(scope="module")
def drive_at(profile, tmp_path_factory):
    """3-minute urban drives with the simulator's receiver noise times ``scale``, each simulated
    when a test first asks for it."""
    drives: dict[float, Drive] = {}

    def get(scale: float) -> Drive:
        if scale not in drives:
            prefix = tmp_path_factory.mktemp("noise") / "drive"
            cfg = SimConfig(duration_s=180.0, seed=5, gps_noise_scale=scale)
            write_drive(
                simulate(cfg, profile),
                prefix,
                command=["test"],
                profile_path=str(PROFILES / "demo.toml"),
            )
            drives[scale] = load_drive(profile, f"{prefix}.log", f"{prefix}.nmea")
        return drives[scale]

    return get


def test_fixes_are_thinned_to_one_per_correlation_time(drive_at):
    drive = drive_at(3.0)  # the likelihood and estimate tests take it too: one simulation
    thinned = one_per_correlation_time(drive, 1.0)
    gaps = [b.time - a.time for a, b in zip(thinned.fixes, thinned.fixes[1:], strict=False)]
    assert min(gaps) >= 1.0 - 1e-3 and len(thinned.fixes) == pytest.approx(
        len(drive.fixes) / 5, rel=0.02
    )


def test_the_search_drive_holds_each_can_signal_and_keeps_every_fix(drive_at):
    drive = drive_at(3.0)
    held = held_at(drive, SEARCH_CAN_PERIOD_S)
    assert held.fixes == drive.fixes and len(held.samples) < len(drive.samples)
    for speed in (True, False):
        times = [s.time for s in held.samples if isinstance(s, SpeedSample) is speed]
        assert min(b - a for a, b in itertools.pairwise(times)) >= SEARCH_CAN_PERIOD_S - 1e-9
    assert held_at(drive, 0.0) is drive


def _straight_then_turning(turns_from_s: float, seconds: float) -> Drive:
    """10 m/s for ``seconds``, the wheel straight until ``turns_from_s`` and then swung from
    side to side every 20 s; a fix a second."""
    samples: list[SpeedSample | SteeringSample] = []
    for i in range(round(seconds * 10)):
        t = i / 10.0
        wheel = 0.0 if t < turns_from_s else (0.5 if int(t // 20.0) % 2 else -0.5)
        samples += [SpeedSample(t, 10.0), SteeringSample(t + 0.05, wheel)]
    fixes = [GpsFix(float(t), 51.6, 5.4 + t * 1e-5) for t in range(round(seconds))]
    return Drive(samples, fixes, len(samples), {})


def test_the_search_takes_the_stretch_that_turns_most():
    """Straight for 700 s, then turning: of the 300 s stretches on the 30 s grid, the earliest
    that lies wholly in the turns; a straight drive gives its first 300 s, a short one all of
    it."""
    drive = _straight_then_turning(700.0, 1200.0)
    cut = turning_stretch(drive, 300.0)
    start = math.ceil(700.0 / TURNING_STEP_S) * TURNING_STEP_S
    assert cut.fixes[0].time == start and cut.fixes[-1].time < start + 300.0
    assert cut.samples[0].time >= start and cut.samples[-1].time < start + 300.0
    straight = turning_stretch(_straight_then_turning(math.inf, 1200.0), 300.0)
    assert straight.fixes[0].time == 0.0 and straight.fixes[-1].time < 300.0
    assert turning_stretch(drive, 1e6) is drive


def test_a_figure_left_in_a_lower_mode_is_found_by_the_scan(profile, monkeypatch):
    """log L in closed form, falling gently from the floor of the error in turns and peaking at
    0.3 (as one IDF drive's does): the local search from 0.05 runs down to the floor, leaves the
    figure unidentified, and the scan of its range starts it again near the peak."""
    peak_u = math.log(0.3)

    def log_l(drive_profile, _drive, _method="kinematic"):
        u = math.log(drive_profile.estimator.yaw_model_rel)
        value = 300.0 * math.exp(-((u - peak_u) ** 2) / 0.18) - 10.0 * u
        return Likelihood(value, 100, 100, 2.0)

    monkeypatch.setattr(noise_estimation, "likelihood", log_l)
    drive = _straight_then_turning(0.0, 200.0)
    result = estimate_noise(profile, drive, figures=("yaw_model_rel",))
    assert result.identified == ("yaw_model_rel",)
    assert abs(math.log(result.figures["yaw_model_rel"]) - peak_u) < math.log(2.0) / 4.0


def _white_and_yaw_log_l(monkeypatch, value_of):
    """The search's log L made ``value_of(white noise, ln error in turns)`` over 100 fixes of
    one innovation each; the (white, yaw) of every replay, in order, is returned."""
    replayed: list[tuple[float, float]] = []

    def log_l(drive_profile, _drive, _method="kinematic"):
        white, yaw = (
            drive_profile.estimator.gps_white_sigma_m,
            drive_profile.estimator.yaw_model_rel,
        )
        replayed.append((white, yaw))
        return Likelihood(value_of(white, math.log(yaw)), 100, 100, 2.0)

    monkeypatch.setattr(noise_estimation, "likelihood", log_l)
    return replayed


def test_a_scan_whose_figure_runs_to_its_bound_costs_no_whole_search(profile, monkeypatch):
    """log L in closed form: the white noise peaks at 0.8 m, and the error in turns falls from
    0.05 to its floor but climbs steeply past 0.2 to its ceiling. The scan finds 0.32 better,
    the search along that figure alone runs to the ceiling, where it is bounded, not identified:
    the restart is dropped without a replay that moves the white noise."""
    replayed = _white_and_yaw_log_l(
        monkeypatch,
        lambda white, u: (
            -50.0 * math.log(white / 0.8) ** 2 - 10.0 * u + 400.0 * max(0.0, u - math.log(0.2))
        ),
    )
    drive = _straight_then_turning(0.0, 200.0)
    result = estimate_noise(profile, drive, figures=("gps_white_sigma_m", "yaw_model_rel"))
    assert result.identified == ("gps_white_sigma_m",)
    assert result.figures["yaw_model_rel"] == profile.estimator.yaw_model_rel
    white = result.figures["gps_white_sigma_m"]
    assert abs(math.log(white / 0.8)) < 0.05
    restarted = [w for w, yaw in replayed if yaw > 0.2]
    assert restarted and all(w == pytest.approx(white, rel=1e-3) for w in restarted)


def test_a_restart_leaves_a_figure_the_first_search_did_not_identify_alone(profile, monkeypatch):
    """log L in closed form: the error in turns in a lower mode, as above, and the white noise
    on a gentle slope down to its floor, where it is bounded, not identified. The restart the
    scan of the error in turns starts searches that figure, not the white noise again: no
    replay of it moves the white noise off the profile's value."""
    peak_u = math.log(0.3)
    replayed = _white_and_yaw_log_l(
        monkeypatch,
        lambda white, u: (
            300.0 * math.exp(-((u - peak_u) ** 2) / 0.18) - 10.0 * u - 20.0 * math.log(white)
        ),
    )
    drive = _straight_then_turning(0.0, 200.0)
    result = estimate_noise(profile, drive, figures=("gps_white_sigma_m", "yaw_model_rel"))
    assert result.identified == ("yaw_model_rel",)
    assert abs(math.log(result.figures["yaw_model_rel"]) - peak_u) < math.log(2.0) / 4.0
    white = profile.estimator.gps_white_sigma_m
    assert result.figures["gps_white_sigma_m"] == white
    restarted = [w for w, yaw in replayed if yaw > 0.2]
    assert restarted and all(w == white for w in restarted)


def test_the_white_noise_is_found_within_its_stated_sigma_of_the_truth(profile, drive_at):
    """Three times the simulator's receiver (white 1.2 m, bias 3.6 m), the bias given: the
    Newton search lands within 3 of its stated sigmas of the true white noise, on the drive
    with its CAN held at 25 Hz."""
    drive = drive_at(3.0)
    truth = replace(profile.estimator, gps_bias_sigma_m=3.0 * GPS_BIAS_SIGMA_M)
    result = estimate_noise(
        replace(profile, estimator=truth), drive, figures=("gps_white_sigma_m",)
    )
    assert (
        result.identified == ("gps_white_sigma_m",) and result.can_period_s == SEARCH_CAN_PERIOD_S
    )
    sigma_u = result.sigma_log["gps_white_sigma_m"]
    assert 0.0 < sigma_u < 0.3
    estimate = result.figures["gps_white_sigma_m"]
    assert abs(math.log(estimate / (3.0 * GPS_WHITE_SIGMA_M))) <= 3.0 * sigma_u
    assert result.at_estimate.log_likelihood >= result.at_profile.log_likelihood
    # A handful of replays: the probes either side and a Newton step or two, not an ascent.
    assert result.evaluations <= 12


@pytest.mark.slow
def test_the_estimate_follows_a_known_receiver_noise(profile, drive_at):
    """The simulator's white noise is 0.4 m; three times it must give about three times the
    estimate."""
    estimates = {}
    for scale in (1.0, 3.0):
        drive = drive_at(scale)
        # Both receiver figures: one held wrong makes the other absorb it.
        result = estimate_noise(profile, drive, figures=("gps_white_sigma_m", "gps_bias_sigma_m"))
        assert result.at_estimate.log_likelihood >= result.at_profile.log_likelihood
        estimates[scale] = result.figures["gps_white_sigma_m"]
    truth = 3.0 * GPS_WHITE_SIGMA_M
    assert truth / 1.5 <= estimates[3.0] <= truth * 1.5
    assert 2.0 <= estimates[3.0] / estimates[1.0] <= 6.0


@pytest.mark.slow  # three replays of the 3-minute drive
def test_the_likelihood_is_lower_away_from_the_truth(profile, drive_at):
    drive = drive_at(3.0)
    truth = replace(profile.estimator, gps_bias_sigma_m=3.0 * GPS_BIAS_SIGMA_M)
    at = {
        s: likelihood(replace(profile, estimator=replace(truth, gps_white_sigma_m=s)), drive)
        for s in (0.3, 1.2, 4.8)
    }
    assert at[1.2].log_likelihood > max(at[0.3].log_likelihood, at[4.8].log_likelihood)
    assert at[1.2].fixes == at[0.3].fixes  # the same innovations at every figure: comparable sums


@pytest.mark.slow
def test_the_shipped_ford_figures_are_the_estimate_on_its_drive(tmp_path):
    require_shared_data()
    from canspoofd.evaluation.real_drives import encoded_ford

    shipped = load_profile(PROFILES / "ford_openxc.toml")
    drive = load_drive(shipped, *encoded_ford(FORD.parent.parent, tmp_path))
    # From the shipped figures: they are a maximum the search confirms (from the defaults it now
    # ends on a lower one across the bias-slip ridge: the profile's comment).
    result = estimate_noise(shipped, drive)
    assert set(result.identified) == {"gps_white_sigma_m", "yaw_model_rel", "slip_m2_per_m"}
    # The shipped figures came from a factor-2^(1/4) ascent: the Newton search lands within two
    # of its stated sigmas of them, or within that ascent's half step.
    for name in result.identified:
        sigma_u = result.sigma_log[name]
        gap_u = abs(math.log(result.figures[name] / getattr(shipped.estimator, name)))
        assert gap_u <= max(2.0 * sigma_u, math.log(2.0) / 8.0), (name, gap_u, sigma_u)
    assert result.figures["gps_bias_sigma_m"] == EstimatorConfig().gps_bias_sigma_m
    # The check: at the estimate the innovations' NIS averages about its 2 degrees of freedom.
    assert 1.5 <= result.at_estimate.mean_nis <= 2.5
    assert result.at_estimate.log_likelihood > result.at_profile.log_likelihood


@pytest.mark.slow
def test_a_minute_of_straight_highway_pins_no_figure_down():
    require_shared_data()
    profile = load_profile(PROFILES / "toyota_rav4_2018.toml")
    result = estimate_noise(profile, load_drive(profile, RAV4 / "can0.log", RAV4 / "gps.nmea"))
    assert result.identified == ()
    default = EstimatorConfig()
    assert all(math.isclose(result.figures[k], getattr(default, k)) for k in FIGURES)
