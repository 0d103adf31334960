"""The learned-calibration state file: round trip, atomic writes, corrupt and foreign files,
STATE_DIRECTORY."""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canspoofd.core.estimator.pipeline import CONVERGED_LATENCY_SIGMA_S, converged
from canspoofd.core.online_calibration import CalibrationBounds, LearnedCalibration
from canspoofd.learn import state_file as state_file
from canspoofd.learn.state_file import (
    DEFAULT_STATE_DIRECTORY,
    ESTIMATOR_FIGURES,
    MIN_LATENCY_SIGMA_S,
    STATE_FILE_NAME,
    apply_learned,
    latency_bounds_s,
    learned_well,
    load_state,
    merge_estimator,
    save_state,
    start_profile,
    state_directory,
)
from canspoofd.model.events import Figure
from canspoofd.model.profile import CALIBRATED_FIGURES

LEARNED = LearnedCalibration(
    steering_ratio=15.02,
    steering_offset_deg=1.97,
    speed_scale=0.981,
    spans_used=812,
    updated_time=1767225840.5,
)


def test_round_trip_and_apply(tmp_path, demo_profile):
    path = save_state(LEARNED, demo_profile, tmp_path)
    assert path == tmp_path / STATE_FILE_NAME
    loaded = load_state(demo_profile, tmp_path)
    assert loaded.status == "loaded" and loaded.calibration == LEARNED
    applied = apply_learned(demo_profile, loaded.calibration)
    assert (applied.steering_ratio, applied.steering_offset_deg, applied.speed_scale) == (
        15.02,
        1.97,
        0.981,
    )
    assert (
        applied.wheelbase_m == demo_profile.wheelbase_m
        and apply_learned(demo_profile, None) is demo_profile
    )


def test_applied_values_are_bounded(tmp_path, demo_profile):
    wild = replace(LEARNED, steering_ratio=1000.0, speed_scale=0.1, steering_offset_deg=-90.0)
    applied = apply_learned(demo_profile, wild)
    assert applied.steering_ratio == pytest.approx(2 * demo_profile.steering_ratio)
    assert applied.speed_scale == pytest.approx(
        0.9
    ) and applied.steering_offset_deg == pytest.approx(-15.0)


def test_crash_mid_write_leaves_the_old_file(tmp_path, demo_profile, monkeypatch):
    save_state(LEARNED, demo_profile, tmp_path)

    def crash(*_args, **_kwargs):
        raise OSError("power cut")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        save_state(replace(LEARNED, steering_ratio=11.0), demo_profile, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [STATE_FILE_NAME]  # no temporary left behind
    assert load_state(demo_profile, tmp_path).calibration == LEARNED


@pytest.mark.parametrize(
    "text",
    [
        "",
        "{not json",
        "[1, 2]",
        '{"schema": 1}',
        '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": "x", '
        '"steering_offset_deg": 0, "speed_scale": 1}',
        '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": -3, '
        '"steering_offset_deg": 0, "speed_scale": 1}',
    ],
)
def test_corrupt_file_is_ignored_with_a_warning(tmp_path, demo_profile, text, capsys):
    vehicle = json.dumps({"name": demo_profile.name, "dbc_path": str(demo_profile.dbc_path)})
    (tmp_path / STATE_FILE_NAME).write_text(text.replace("VEHICLE", vehicle))
    counts: Counter[str] = Counter()
    loaded = load_state(demo_profile, tmp_path, counts=counts)
    assert loaded.calibration is None and loaded.status in ("corrupt", "other_vehicle")
    assert counts[f"state_{loaded.status}"] == 1
    captured = capsys.readouterr()
    assert "calibration_state_ignored" in captured.err + captured.out


def test_another_car_is_ignored(tmp_path, demo_profile):
    save_state(LEARNED, demo_profile, tmp_path)
    other_name = replace(demo_profile, name="someone else's car")
    other_dbc = replace(demo_profile, dbc_path=Path("/elsewhere/other.dbc"))
    assert load_state(other_name, tmp_path).status == "other_vehicle"
    assert load_state(other_dbc, tmp_path).status == "other_vehicle"


def test_schema_and_missing(tmp_path, demo_profile):
    assert load_state(demo_profile, tmp_path).status == "missing"
    save_state(LEARNED, demo_profile, tmp_path)
    body = json.loads((tmp_path / STATE_FILE_NAME).read_text())
    (tmp_path / STATE_FILE_NAME).write_text(json.dumps({**body, "schema": 99}))
    assert load_state(demo_profile, tmp_path).status == "schema"


def test_state_directory_is_honoured(tmp_path, demo_profile, monkeypatch):
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert state_directory() == DEFAULT_STATE_DIRECTORY == Path("/var/lib/canspoofd")
    monkeypatch.setenv("STATE_DIRECTORY", f"{tmp_path / 'sd'}:/other")
    save_state(LEARNED, demo_profile)
    assert (tmp_path / "sd" / STATE_FILE_NAME).exists()
    assert load_state(demo_profile).calibration == LEARNED
    assert state_directory(tmp_path) == tmp_path  # an explicit directory still wins
    assert not os.path.exists("/other")


# -- hostile contents: the file outlives the run, and whoever can write it can put anything there --


def _vehicle(profile) -> dict[str, str]:
    return {"name": profile.name, "dbc_path": str(profile.dbc_path)}


def _body(profile, **values) -> dict[str, object]:
    return {
        "schema": 1,
        "vehicle": _vehicle(profile),
        "steering_ratio": 12.0,
        "steering_offset_deg": 0.0,
        "speed_scale": 1.0,
        "spans_used": 10,
        "updated_time": 1.0,
        **values,
    }


@pytest.mark.parametrize(
    "text, status",
    [
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": '
            + "9" * 400
            + ', "steering_offset_deg": 0, '
            '"speed_scale": 1}',
            "corrupt",
        ),  # float() of it: OverflowError
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 12, "steering_offset_deg": 0, '
            '"speed_scale": 1, "updated_time": ' + "9" * 400 + "}",
            "loaded",
        ),  # the time is only informative: dropped
        ("[" * 100_000 + "]" * 100_000, "corrupt"),  # RecursionError in the parser
        ('{"a": ' * 50_000 + "1" + "}" * 50_000, "corrupt"),
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 1e9, "steering_offset_deg": 0, '
            '"speed_scale": 1}',
            "out_of_bounds",
        ),  # not clamped to a bound and applied: that false-alarms a clean drive
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 12, "steering_offset_deg": -40, '
            '"speed_scale": 1}',
            "out_of_bounds",
        ),
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 12, "steering_offset_deg": 0, '
            '"speed_scale": 1.5}',
            "out_of_bounds",
        ),
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 12, "steering_offset_deg": 0, '
            '"speed_scale": 1e999}',
            "corrupt",
        ),  # json reads 1e999 as inf
        (
            '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": 12, "steering_offset_deg": NaN, '
            '"speed_scale": 1}',
            "corrupt",
        ),
        (" " * (state_file.MAX_STATE_BYTES + 1), "corrupt"),  # not read whole
    ],
)
def test_hostile_contents_never_raise_and_never_leave_the_bounds(
    tmp_path, demo_profile, text, status
):
    (tmp_path / STATE_FILE_NAME).write_text(
        text.replace("VEHICLE", json.dumps(_vehicle(demo_profile)))
    )
    counts: Counter[str] = Counter()
    loaded = load_state(demo_profile, tmp_path, counts=counts)
    assert loaded.status == status and counts == Counter({f"state_{status}": 1})
    assert (loaded.calibration is None) == (status != "loaded")
    if loaded.calibration is not None:
        assert loaded.calibration.updated_time is None


def _assert_safe(loaded, profile) -> None:
    if loaded.calibration is None:
        assert loaded.status != "loaded"
        return
    assert loaded.status == "loaded"
    assert CalibrationBounds.around(profile).outside(loaded.calibration) == []
    assert loaded.calibration.spans_used >= 0
    assert loaded.calibration.updated_time is None or math.isfinite(loaded.calibration.updated_time)
    bounds = CalibrationBounds.around(profile)
    for name, figure in loaded.estimator.items():
        low, high = latency_bounds_s(profile) if name == "gps_latency_s" else getattr(bounds, name)
        assert low <= figure.value <= high
        assert figure.sigma is not None and 0 < figure.sigma < math.inf


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats()
    | st.text(),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)
NUMBERS = (
    st.floats()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(min_value=0.0, max_value=40.0)
    | st.floats(min_value=0.85, max_value=1.15)
    | JSON_VALUES
)
FIELDS = ("steering_ratio", "steering_offset_deg", "speed_scale", "spans_used", "updated_time")
HYPOTHESIS = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@HYPOTHESIS
@given(data=st.binary(max_size=512))
def test_arbitrary_bytes_never_raise(tmp_path, demo_profile, data):
    (tmp_path / STATE_FILE_NAME).write_bytes(data)
    _assert_safe(load_state(demo_profile, tmp_path), demo_profile)


@HYPOTHESIS
@given(body=JSON_VALUES)
def test_arbitrary_json_never_raises(tmp_path, demo_profile, body):
    (tmp_path / STATE_FILE_NAME).write_text(json.dumps(body))
    _assert_safe(load_state(demo_profile, tmp_path), demo_profile)


@HYPOTHESIS
@given(values=st.fixed_dictionaries({}, optional=dict.fromkeys(FIELDS, NUMBERS)))
def test_arbitrary_values_in_a_well_formed_file_stay_in_bounds(tmp_path, demo_profile, values):
    body = {k: v for k, v in _body(demo_profile).items() if k not in FIELDS} | values
    (tmp_path / STATE_FILE_NAME).write_text(json.dumps(body))
    _assert_safe(load_state(demo_profile, tmp_path), demo_profile)


@pytest.mark.parametrize("kind", ["fifo", "directory", "device"])
def test_a_state_path_that_is_no_regular_file_is_unreadable_not_a_hang(
    tmp_path, demo_profile, kind
):
    path = tmp_path / STATE_FILE_NAME
    if kind == "fifo":
        os.mkfifo(path)  # open() for reading would wait for a writer forever
    elif kind == "directory":
        path.mkdir()
    else:
        path.symlink_to("/dev/zero")  # endless
    assert load_state(demo_profile, tmp_path).status == "unreadable"


# -- the estimator's figures and what was learned well ---------------------------------------------

ESTIMATOR = {
    "steering_ratio": Figure(13.4, 0.11),
    "steering_offset_deg": Figure(0.7, 0.12),
    "speed_scale": Figure(1.002, 0.001),
    "gps_latency_s": Figure(0.12, 0.004),
}


@pytest.fixture
def spec_profile(demo_profile):
    """The demo car as a spec sheet gives it: calibrated for nothing."""
    return replace(demo_profile, calibrated=frozenset())


def test_the_estimator_section_and_the_flags_round_trip(tmp_path, spec_profile):
    save_state(
        LEARNED,
        spec_profile,
        tmp_path,
        steering_valid=True,
        scale_valid=False,
        estimator=ESTIMATOR,
    )
    loaded = load_state(spec_profile, tmp_path)
    assert loaded.status == "loaded" and loaded.calibration == LEARNED
    assert (loaded.steering_valid, loaded.scale_valid) == (True, False)
    assert loaded.estimator == ESTIMATOR
    assert json.loads((tmp_path / STATE_FILE_NAME).read_text())["schema"] == 1


def test_an_older_file_without_them_still_loads_and_marks_nothing(tmp_path, spec_profile):
    (tmp_path / STATE_FILE_NAME).write_text(json.dumps(_body(spec_profile, steering_ratio=13.0)))
    loaded = load_state(spec_profile, tmp_path)
    assert loaded.status == "loaded" and loaded.calibration is not None
    assert (loaded.steering_valid, loaded.scale_valid, dict(loaded.estimator)) == (False, False, {})
    started = start_profile(spec_profile, loaded)
    assert started.steering_ratio == 13.0 and started.calibrated == frozenset()
    assert started.estimator == spec_profile.estimator


def test_what_was_learned_well_is_applied_and_marked_calibrated(tmp_path, spec_profile):
    """Ratio and latency converged in the estimator, the offset not (sigma 2 deg over the
    calibrated 1.5); the online learner found the speed scale, not the steering."""
    estimator = {**ESTIMATOR, "steering_offset_deg": Figure(0.7, 2.0)}
    save_state(LEARNED, spec_profile, tmp_path, scale_valid=True, estimator=estimator)
    loaded = load_state(spec_profile, tmp_path)
    assert learned_well(loaded, spec_profile) == {"steering_ratio", "speed_scale"}
    started = start_profile(spec_profile, loaded)
    assert started.calibrated == {"steering_ratio", "speed_scale"}
    assert started.steering_ratio == 13.4  # the estimator's converged figure
    assert started.steering_offset_deg == LEARNED.steering_offset_deg  # the online learner's
    assert started.speed_scale == 1.002  # both have it: the estimator's wins
    assert started.estimator.gps_latency_s == 0.12
    # 4 ms learned: started at the floor, not tighter.
    assert started.estimator.gps_latency_sigma_s == MIN_LATENCY_SIGMA_S
    # The estimator starts from the calibrated priors for the figures marked so.
    priors = started.priors
    assert priors.gain_sigma == spec_profile.estimator.gain_sigma
    assert priors.speed_scale_sigma == spec_profile.estimator.speed_scale_sigma
    assert priors.offset_sigma_deg == spec_profile.estimator.uncalibrated_offset_sigma_deg


def test_a_latency_not_converged_leaves_the_configured_one(tmp_path, spec_profile):
    cfg = spec_profile.estimator
    for sigma_s, started_sigma_s in ((0.03, 0.03), (cfg.gps_latency_sigma_s, None)):
        latency = Figure(0.12, sigma_s)
        save_state(LEARNED, spec_profile, tmp_path, estimator={"gps_latency_s": latency})
        started = start_profile(spec_profile, load_state(spec_profile, tmp_path))
        if started_sigma_s is None:  # 0.1 s is not within half the prior
            assert started.estimator == cfg
        else:
            assert started.estimator.gps_latency_s == 0.12
            assert started.estimator.gps_latency_sigma_s == started_sigma_s


def test_a_configured_calibration_stays_and_a_refused_file_changes_nothing(tmp_path, demo_profile):
    save_state(LEARNED, demo_profile, tmp_path)  # nothing valid, nothing converged
    started = start_profile(demo_profile, load_state(demo_profile, tmp_path))
    assert started.calibrated == demo_profile.calibrated == frozenset(CALIBRATED_FIGURES)
    refused = load_state(replace(demo_profile, name="another car"), tmp_path)
    assert start_profile(demo_profile, refused) is demo_profile


def test_converged_is_judged_against_the_calibrated_priors(spec_profile):
    cfg = spec_profile.estimator
    at_the_bar = {
        "steering_ratio": Figure(13.0, spec_profile.steering_ratio * cfg.gain_sigma),
        "steering_offset_deg": Figure(0.0, cfg.offset_sigma_deg),
        "speed_scale": Figure(1.0, cfg.speed_scale_sigma),
        "gps_latency_s": Figure(0.1, CONVERGED_LATENCY_SIGMA_S),
    }
    assert converged(at_the_bar, spec_profile) == set(ESTIMATOR_FIGURES)
    over = {name: Figure(f.value, f.sigma * 1.01) for name, f in at_the_bar.items()}
    assert converged(over, spec_profile) == frozenset()
    assert converged({"gps_latency_s": Figure(0.1, None)}, spec_profile) == frozenset()


def test_a_converged_figure_is_replaced_only_by_a_converged_one(spec_profile):
    saved = {"steering_ratio": Figure(13.4, 0.11), "gps_latency_s": Figure(0.12, 0.2)}
    restarted = {"steering_ratio": Figure(12.4, 3.1), "gps_latency_s": Figure(0.0, 0.1)}
    assert merge_estimator(saved, restarted, spec_profile) == {
        "steering_ratio": Figure(13.4, 0.11),  # kept
        "gps_latency_s": Figure(0.0, 0.1),  # neither converged: this run's
    }
    better = {"steering_ratio": Figure(13.5, 0.09)}
    assert merge_estimator(saved, better, spec_profile)["steering_ratio"] == Figure(13.5, 0.09)
    assert merge_estimator({}, {}, spec_profile) == {}


def test_figures_outside_the_bounds_are_not_saved_so_the_file_still_loads(tmp_path, spec_profile):
    wild = {
        **ESTIMATOR,
        "steering_ratio": Figure(1000.0, 0.1),
        "gps_latency_s": Figure(0.1, math.nan),
        "curvature_coeffs": Figure(1.0, 0.1),  # not one the file keeps
    }
    save_state(LEARNED, spec_profile, tmp_path, estimator=wild)
    loaded = load_state(spec_profile, tmp_path)
    assert loaded.status == "loaded"
    assert set(loaded.estimator) == {"steering_offset_deg", "speed_scale"}


def _with_estimator(profile, section, **values) -> str:
    return json.dumps(_body(profile, estimator=section, **values))


@pytest.mark.parametrize(
    "section, values, status",
    [
        ({"steering_ratio": {"value": math.nan, "sigma": 0.1}}, {}, "corrupt"),
        ({"speed_scale": {"value": 1.0, "sigma": math.inf}}, {}, "corrupt"),
        ({"steering_ratio": {"value": 1e300, "sigma": 0.1}}, {}, "out_of_bounds"),
        ({"steering_ratio": {"value": 10**400, "sigma": 0.1}}, {}, "corrupt"),
        ({"steering_ratio": {"value": 30.0, "sigma": 0.1}}, {}, "out_of_bounds"),  # > 2 x 12.4
        ({"steering_offset_deg": {"value": 20.0, "sigma": 0.1}}, {}, "out_of_bounds"),
        ({"speed_scale": {"value": 1.2, "sigma": 0.001}}, {}, "out_of_bounds"),
        ({"gps_latency_s": {"value": 5.0, "sigma": 0.01}}, {}, "out_of_bounds"),
        ({"gps_latency_s": {"value": -1.5, "sigma": 0.01}}, {}, "out_of_bounds"),
        ({"gps_latency_s": {"value": 0.1, "sigma": 0.0}}, {}, "out_of_bounds"),
        ({"gps_latency_s": {"value": 0.1, "sigma": -0.01}}, {}, "out_of_bounds"),
        ({"steering_ratio": {"value": "13", "sigma": 0.1}}, {}, "corrupt"),
        ({"steering_ratio": {"value": True, "sigma": 0.1}}, {}, "corrupt"),
        ({"steering_ratio": {"value": 13.0}}, {}, "corrupt"),
        ({"steering_ratio": [13.0, 0.1]}, {}, "corrupt"),
        ([1, 2], {}, "corrupt"),
        ("estimator", {}, "corrupt"),
        ({}, {"steering_valid": "yes"}, "corrupt"),
        ({}, {"scale_valid": 1}, "corrupt"),
        ({"curvature": {"value": "anything"}}, {}, "loaded"),  # a name this version ignores
        # A sigma no learning would end at: loaded, and converged for nothing.
        ({"steering_ratio": {"value": 13.0, "sigma": 1e300}}, {}, "loaded"),
    ],
)
def test_a_hostile_estimator_section_never_raises_and_is_refused_whole(
    tmp_path, spec_profile, section, values, status
):
    (tmp_path / STATE_FILE_NAME).write_text(_with_estimator(spec_profile, section, **values))
    counts: Counter[str] = Counter()
    loaded = load_state(spec_profile, tmp_path, counts=counts)
    assert loaded.status == status and counts == Counter({f"state_{status}": 1})
    _assert_safe(loaded, spec_profile)
    assert start_profile(spec_profile, loaded).calibrated == frozenset()


@HYPOTHESIS
@given(section=JSON_VALUES | st.dictionaries(st.sampled_from(ESTIMATOR_FIGURES), JSON_VALUES))
def test_an_arbitrary_estimator_section_never_raises(tmp_path, demo_profile, section):
    (tmp_path / STATE_FILE_NAME).write_text(_with_estimator(demo_profile, section))
    loaded = load_state(demo_profile, tmp_path)
    _assert_safe(loaded, demo_profile)
    start_profile(demo_profile, loaded)
