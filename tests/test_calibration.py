"""Calibration recovers a known steering ratio and offset from a simulated drive, the speed scale
and the offset from a straight one, says which it measured, and refuses bad drives."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from canspoofd.errors import CalibrationError
from canspoofd.learn.calibration import calibrate, golden_minimum, reconstruction_error
from canspoofd.learn.noise_estimation import (
    SEARCH_CAN_PERIOD_S,
    SEARCH_SPAN_S,
    held_at,
    likelihood,
    turning_stretch,
)
from canspoofd.model.profile import CALIBRATED_FIGURES, load_profile, render_profile
from canspoofd.offline.replay import load_drive
from canspoofd.sim.simulate import SimConfig, simulate, write_drive
from conftest import FORD, IDF, PROFILES, RAV4, require_shared_data

TRUE_RATIO, TRUE_OFFSET_DEG = 15.0, 2.0
# CAN speed = true speed * (1 + error), so the true speed scale is 1 / (1 + error).
SPEED_SCALE_ERROR = 0.02
TRUE_SPEED_SCALE = 1.0 / (1.0 + SPEED_SCALE_ERROR)
PARTIAL = frozenset({"speed_scale", "steering_offset_deg"})


def simulated_drive(directory, duration_s: float, scenario="urban", speed_scale_error=0.0):
    """A drive of a car whose real ratio and offset differ from its profile's."""
    profile = load_profile(PROFILES / "demo.toml")
    cfg = SimConfig(
        scenario=scenario,
        duration_s=duration_s,
        seed=11,
        true_steering_ratio=TRUE_RATIO,
        true_steering_offset_deg=TRUE_OFFSET_DEG,
        speed_scale_error=speed_scale_error,
    )
    prefix = directory / "drive"
    write_drive(
        simulate(cfg, profile), prefix, command=["test"], profile_path=str(PROFILES / "demo.toml")
    )
    return profile, load_drive(profile, f"{prefix}.log", f"{prefix}.nmea")


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """Four minutes: enough turning for Method II's curvature fit to be within 12 % of the truth."""
    return simulated_drive(tmp_path_factory.mktemp("cal"), 240.0)


@pytest.fixture(scope="module")
def calibrated(simulated):
    """The calibration of the four-minute drive, shared: it replays the drive for each trial."""
    profile, drive = simulated
    return calibrate(profile, drive, noise=False)


@pytest.fixture(scope="module")
def short_drive(tmp_path_factory):
    """90 s: past the refusals' first checks (60 s moving, 10 s turning), quick to simulate."""
    return simulated_drive(tmp_path_factory.mktemp("cal_short"), 90.0)


@pytest.fixture(scope="module")
def highway(tmp_path_factory):
    """Two minutes of highway (curves of 500-1500 m radius: no turn for the ratio), a 2 % speed
    error, calibrated once from the demo profile as a spec sheet gives it (nothing calibrated)."""
    demo, drive = simulated_drive(
        tmp_path_factory.mktemp("cal_highway"), 120.0, "highway", SPEED_SCALE_ERROR
    )
    profile = replace(demo, calibrated=frozenset())
    return profile, drive, calibrate(profile, drive, noise=False)


def test_straight_highway_gives_speed_scale_and_offset(highway):
    profile, _, result = highway
    assert result.partial_reason.startswith("drive too straight") and result.turning_s == 0.0
    assert result.measured == PARTIAL
    # Within three of their stated standard errors, which are tighter than the calibrated priors.
    assert result.steering_offset_sigma_deg < profile.estimator.offset_sigma_deg
    assert result.steering_offset_deg == pytest.approx(
        TRUE_OFFSET_DEG, abs=3 * result.steering_offset_sigma_deg
    )
    assert result.speed_scale_sigma < profile.estimator.speed_scale_sigma
    assert result.speed_scale == pytest.approx(TRUE_SPEED_SCALE, abs=3 * result.speed_scale_sigma)
    # The 2 % speed error is resolved, not within the precision of a scale of 1.
    assert abs(result.speed_scale - 1.0) > 3 * result.speed_scale_sigma
    # The ratio and Method II are the profile's (12.4, none), not the car's 15.
    assert result.steering_ratio == profile.steering_ratio and result.regression_coeffs == ()
    assert result.after_regression is None
    assert result.after_kinematic.mean_m < result.before_kinematic.mean_m


def test_straight_calibration_is_written_with_its_figures_and_loads(highway, tmp_path):
    profile, _, result = highway
    out = tmp_path / "highway.toml"
    out.write_text(render_profile(result.apply(profile), relative_to=tmp_path))
    assert 'calibrated = ["steering_offset_deg", "speed_scale"]' in out.read_text()
    again = load_profile(out)
    assert again.calibrated == PARTIAL and again.steering_ratio == profile.steering_ratio
    assert again.steering_offset_deg == pytest.approx(result.steering_offset_deg, abs=1e-3)
    # The estimator gives the measured figures the calibrated priors, the ratio the spec sheet's.
    priors = again.priors
    assert priors.offset_sigma_deg == again.estimator.offset_sigma_deg
    assert priors.speed_scale_sigma == again.estimator.speed_scale_sigma
    assert priors.gain_sigma == again.estimator.uncalibrated_gain_sigma


def test_a_calibrated_ratio_the_drive_kept_stays_calibrated(highway):
    profile, _, result = highway
    fitted = result.apply(replace(profile, calibrated=frozenset({"steering_ratio"})))
    assert fitted.calibrated == frozenset(CALIBRATED_FIGURES)
    assert result.apply(profile).calibrated == PARTIAL


@pytest.mark.slow
def test_recovers_a_known_ratio_and_offset(simulated, calibrated):
    profile, drive = simulated
    assert profile.steering_ratio == 12.4  # what the profile wrongly believes
    result = calibrated
    assert result.steering_ratio == pytest.approx(TRUE_RATIO, abs=0.4)
    assert result.steering_offset_deg == pytest.approx(TRUE_OFFSET_DEG, abs=0.5)
    assert result.speed_scale == pytest.approx(1.0, abs=0.02)
    assert result.after_kinematic.mean_m < result.before_kinematic.mean_m
    # Method II's fitted curvature where the drive turned: the truth is sin(delta / r) / l.
    fitted = result.apply(profile)
    from canspoofd.core.paper.regression import RegressionModel

    model = RegressionModel(result.regression_coeffs)
    for wheel_rad in (1.5, 3.0, -1.5, -3.0):
        truth = math.sin(wheel_rad / TRUE_RATIO) / profile.wheelbase_m
        assert model.curvature_per_m(wheel_rad) == pytest.approx(truth, rel=0.12)
    assert reconstruction_error(fitted, drive, "regression").mean_m < 2.0


@pytest.mark.slow
def test_the_noise_figures_are_estimated_under_the_priors_the_profile_claims(simulated):
    """From a spec sheet (nothing calibrated): the likelihood the estimate reports is the one of
    the profile as written, with its calibrated priors, not the spec sheet's wider ones."""
    demo, drive = simulated
    spec_sheet = replace(demo, calibrated=frozenset())
    result = calibrate(spec_sheet, drive)
    written = result.apply(spec_sheet)
    assert written.calibrated == frozenset(CALIBRATED_FIGURES)
    searched = held_at(turning_stretch(drive, SEARCH_SPAN_S), SEARCH_CAN_PERIOD_S)
    reported = result.noise.at_estimate.log_likelihood if result.noise else math.nan
    # To the written profile's rounding of the car's figures (a part in 10^6 here) ...
    assert likelihood(written, searched).log_likelihood == pytest.approx(reported, rel=1e-5)
    # ... which is far from what the spec sheet's priors give.
    wide = likelihood(replace(written, calibrated=frozenset()), searched).log_likelihood
    assert wide != pytest.approx(reported, rel=1e-3)


@pytest.mark.slow
def test_calibrated_profile_is_written_and_loads(simulated, calibrated, tmp_path):
    profile, _ = simulated
    out = tmp_path / "cal.toml"
    out.write_text(render_profile(calibrated.apply(profile), relative_to=tmp_path))
    assert "calibrated = true" in out.read_text()
    again = load_profile(out)
    assert (
        again.steering_ratio == pytest.approx(TRUE_RATIO, abs=0.4)
        and len(again.regression_coeffs) == 4
    )
    assert calibrated.measured == again.calibrated == frozenset(CALIBRATED_FIGURES)


def test_golden_section_finds_a_minimum_to_its_tolerance_in_few_evaluations():
    calls: list[float] = []

    def error(r: float) -> float:
        calls.append(r)
        return (r - 13.537) ** 2 + 2.0

    found = golden_minimum(error, 11.0, 20.0, 0.05)
    assert abs(found - 13.537) <= 0.05
    # ln(9 / 0.05) / ln(phi) = 10.8 bracket reductions, one evaluation each, and the first two.
    assert len(calls) <= 13
    # A minimum at the bracket's end is found there, not inside.
    assert golden_minimum(lambda r: r, 11.0, 20.0, 0.05) == pytest.approx(11.0, abs=0.05)


def test_too_short_a_drive_is_refused(short_drive):
    profile, drive = short_drive
    short = replace(drive, fixes=drive.fixes[:200])  # 40 s at 5 Hz, under 20 s of it straight
    with pytest.raises(CalibrationError, match=r"drive too short: .* s straight"):
        calibrate(profile, short)


def test_inverted_sign_is_named(short_drive):
    profile, drive = short_drive
    flipped = replace(profile, steering=replace(profile.steering, positive="right"))
    from canspoofd.model.samples import SteeringSample

    mirrored = replace(
        drive,
        samples=[
            replace(s, steering_wheel_rad=-s.steering_wheel_rad)
            if isinstance(s, SteeringSample)
            else s
            for s in drive.samples
        ],
    )
    with pytest.raises(CalibrationError, match='set positive = "left"'):
        calibrate(flipped, mirrored)


def test_real_straight_highway_gives_speed_scale_and_offset():
    """The RAV4's minute of highway: too short and too straight for the ratio."""
    require_shared_data()
    profile = load_profile(PROFILES / "toyota_rav4_2018.toml")
    drive = load_drive(profile, RAV4 / "can0.log", RAV4 / "gps.nmea")
    result = calibrate(profile, drive, noise=False)
    assert "too straight" in result.partial_reason and result.measured == PARTIAL
    assert result.steering_ratio == profile.steering_ratio
    assert result.after_kinematic.mean_m < result.before_kinematic.mean_m


@pytest.mark.slow
def test_calibrates_the_real_ford(tmp_path):
    require_shared_data()
    from canspoofd.evaluation.real_drives import encoded_ford

    profile = load_profile(PROFILES / "ford_openxc.toml")
    can_log, nmea = encoded_ford(FORD.parent.parent, tmp_path)
    result = calibrate(profile, load_drive(profile, can_log, nmea))
    assert 11.0 <= result.steering_ratio <= 20.0
    assert result.after_kinematic.mean_m <= result.before_kinematic.mean_m
    assert math.isfinite(result.after_regression.mean_m) and result.after_regression.max_m < 30.0
    # The noise figures are estimated on the calibrated car and written with it.
    assert result.noise is not None and result.noise.identified
    out = tmp_path / "ford.calibrated.toml"
    out.write_text(render_profile(result.apply(profile), relative_to=tmp_path))
    again = load_profile(out)
    for name, value in result.noise.figures.items():
        assert getattr(again.estimator, name) == value


# `calibrate --no-noise` on the first 600 s of this IDF drive, its fixes on the CAN clock, with the
# grid sweep this search replaced (commit 3dff3ae): ratio, offset and speed scale.
IDF_DRIVE = "20210215_072115"
GRID_SWEEP = {"steering_ratio": 13.55, "steering_offset_deg": 0.017, "speed_scale": 0.99973}


def idf_drive(seconds: float = math.inf):
    """The IDF spec sheet and that drive, its fixes on the CAN clock as `--gps-offset auto` puts
    them, cut to its first ``seconds``."""
    require_shared_data()
    from canspoofd.offline.gps_offset import estimate_gps_offset

    profile = load_profile(IDF / "idf.toml")
    drive = load_drive(profile, IDF / IDF_DRIVE / "can0.log.gz", IDF / IDF_DRIVE / "gps.nmea")
    offset = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
    )
    drive = drive.with_gps_offset(offset.offset_s)
    return profile, drive.between(-math.inf, drive.fixes[0].time + seconds)


@pytest.mark.slow
def test_the_golden_section_sweep_gives_the_grid_sweeps_figures_on_a_real_drive():
    profile, drive = idf_drive(600.0)
    result = calibrate(profile, drive, noise=False)
    # Within the grid's resolution (0.05, 0.1 deg), in at most 45 replays (the grid took 68).
    assert result.steering_ratio_swept == pytest.approx(GRID_SWEEP["steering_ratio"], abs=0.05)
    assert result.steering_offset_deg == pytest.approx(GRID_SWEEP["steering_offset_deg"], abs=0.1)
    assert result.speed_scale == pytest.approx(GRID_SWEEP["speed_scale"], abs=1e-5)
    assert len(result.sweep) <= 46  # and the profile's ratio's error, as written
    # The 64 s of turns of those 600 s give least squares 13.9 +- 7 %: too few to claim the
    # ratio to the calibrated prior's 5 %, so the profile's stays.
    assert result.steering_ratio_source == "profile"
    assert result.steering_ratio == profile.steering_ratio
    assert "least squares on the turns" in result.partial_reason
    assert "commission" in result.partial_reason


@pytest.mark.slow
def test_a_ratio_the_sweep_misses_on_a_motorway_drive_is_least_squares_on_the_turns():
    """The whole of that drive, mostly motorway: the sweep's error hardly depends on the ratio
    there, and it parts from least squares on the turning spans by far more than the calibrated
    prior's 5 %."""
    profile, drive = idf_drive()
    result = calibrate(profile, drive, noise=False)
    assert result.steering_ratio_least_squares is not None
    assert result.steering_ratio_swept is not None
    parted = abs(math.log(result.steering_ratio_swept / result.steering_ratio_least_squares))
    assert parted > profile.estimator.gain_sigma
    # The 170 s of turns measure it to 3-4 %: least squares' is written and claimed, within
    # 5 % of what the estimator itself learns on this drive (12.31, docs/cross_drive.md).
    assert result.steering_ratio_source == "least_squares"
    assert result.steering_ratio_sigma <= profile.estimator.gain_sigma
    assert result.steering_ratio == pytest.approx(12.31, rel=0.05)
    assert result.apply(profile).calibrated == frozenset(CALIBRATED_FIGURES)


@pytest.mark.slow
def test_a_kept_ratio_of_more_digits_than_the_sweep_rounds_to_is_kept_as_written():
    """The profile's ratio stays where the turns are too few (those 600 s): one written to more
    digits than the sweep's 0.001 is still replayed for the error after, and kept exactly."""
    profile, drive = idf_drive(600.0)
    result = calibrate(replace(profile, steering_ratio=15.0004), drive, noise=False)
    assert result.steering_ratio_source == "profile" and result.steering_ratio == 15.0004
    assert result.after_kinematic.fixes > 0
