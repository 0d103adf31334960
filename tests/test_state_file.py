"""The learned-calibration state file: round trip, atomic writes, corrupt and foreign files, STATE_DIRECTORY."""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest

from canspoofd import state_file
from canspoofd.online_calibration import LearnedCalibration
from canspoofd.state_file import (DEFAULT_STATE_DIRECTORY, STATE_FILE_NAME, apply_learned, load_state, save_state,
                                  state_directory)

LEARNED = LearnedCalibration(steering_ratio=15.02, steering_offset_deg=1.97, speed_scale=0.981, spans_used=812,
                             updated_time=1767225840.5)


def test_round_trip_and_apply(tmp_path, demo_profile):
    path = save_state(LEARNED, demo_profile, tmp_path)
    assert path == tmp_path / STATE_FILE_NAME
    loaded = load_state(demo_profile, tmp_path)
    assert loaded.status == "loaded" and loaded.calibration == LEARNED
    applied = apply_learned(demo_profile, loaded.calibration)
    assert (applied.steering_ratio, applied.steering_offset_deg, applied.speed_scale) == (15.02, 1.97, 0.981)
    assert applied.wheelbase_m == demo_profile.wheelbase_m and apply_learned(demo_profile, None) is demo_profile


def test_applied_values_are_bounded(tmp_path, demo_profile):
    wild = replace(LEARNED, steering_ratio=1000.0, speed_scale=0.1, steering_offset_deg=-90.0)
    applied = apply_learned(demo_profile, wild)
    assert applied.steering_ratio == pytest.approx(2 * demo_profile.steering_ratio)
    assert applied.speed_scale == pytest.approx(0.9) and applied.steering_offset_deg == pytest.approx(-15.0)


def test_crash_mid_write_leaves_the_old_file(tmp_path, demo_profile, monkeypatch):
    save_state(LEARNED, demo_profile, tmp_path)

    def crash(*_args, **_kwargs):
        raise OSError("power cut")

    monkeypatch.setattr(state_file.os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        save_state(replace(LEARNED, steering_ratio=11.0), demo_profile, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [STATE_FILE_NAME]  # no temporary left behind
    assert load_state(demo_profile, tmp_path).calibration == LEARNED


@pytest.mark.parametrize("text", ["", "{not json", "[1, 2]", '{"schema": 1}',
                                  '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": "x", '
                                  '"steering_offset_deg": 0, "speed_scale": 1}',
                                  '{"schema": 1, "vehicle": VEHICLE, "steering_ratio": -3, '
                                  '"steering_offset_deg": 0, "speed_scale": 1}'])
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
