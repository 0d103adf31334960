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

from canspoofd.core.online_calibration import CalibrationBounds, LearnedCalibration
from canspoofd.learn import state_file as state_file
from canspoofd.learn.state_file import (
    DEFAULT_STATE_DIRECTORY,
    STATE_FILE_NAME,
    apply_learned,
    load_state,
    save_state,
    state_directory,
)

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
