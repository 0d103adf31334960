"""Golden replay over vcan_fixtures/: a given log gives these events.

Two layers: each attack is detected within a stated bound after its onset
and clean drives raise no alert (the behaviour), and the alert events match
tests/golden/ exactly (the regression guard). After an intended change of
behaviour, rewrite the golden files with:

    CANSPOOFD_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_replay_golden.py
"""

from __future__ import annotations

import functools
import json
import math
import os

import numpy as np
import pytest

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.data import find_fixture, list_fixtures
from canspoofd.model.events import ALERT_KINDS, IntegrityState, SpoofingDetected
from canspoofd.model.geo import geodesic_distance_m, heading_to_course_deg
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import replay
from canspoofd.sinks.human import explain
from conftest import FIXTURES, REPO

GOLDEN = REPO / "tests" / "golden"

# Seconds from onset to spoofing_detected, (Method I, Method II), paper detector at 5 Hz GPS.
# Method I needs 10 fixes in a row over 15 m (1.8 s at 5 Hz) once the distance is there.
BOUNDS_S = {
    "attack_turn": (10.0, 8.0),  # the paper: 18 s and 15 s
    "attack_jump": (2.0, 0.5),  # 50 m at once
    "attack_delay": (2.0, 0.5),  # 5 s behind at ~10 m/s is ~50 m at once
    "attack_freeze": (12.0, 10.0),  # the gap grows at the car's speed, from a stop sign
    "attack_drift": (20.0, 18.0),  # 3 m/s against a 3 s lag + 6 s window
}
# The consistency detector, same methods: turn <= 5 s; jump, freeze, delay <= 3 s; the 3 m/s drift
# within 15 s.
CONSISTENCY_BOUNDS_S = {
    "attack_turn": 5.0,
    "attack_jump": 3.0,
    "attack_delay": 3.0,
    "attack_freeze": 3.0,
    "attack_drift": 15.0,
}
CLEAN = ("clean_urban", "clean_highway", "dropout_30s")
METHODS = ("kinematic", "regression")


@functools.cache
def _run(name: str, method: str, detector: str = "paper", positions: bool = False) -> tuple:
    fixture = find_fixture(name, FIXTURES)
    profile = load_profile(fixture.profile_path)
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        method=method,
        detector_name=detector,
        positions=positions,
    )
    return tuple(replay(engine, fixture.can_log, fixture.nmea))


def _canon(value, key=""):
    """Golden precision: 1e-7 deg (1 cm) and 1 mm, so library builds may differ in the last bits."""
    if isinstance(value, dict):
        return {k: _canon(v, k) for k, v in value.items()}
    if isinstance(value, float):
        return round(value, 7 if key in ("lat", "lon") else 3)
    return value


GOLDEN_KINDS = ALERT_KINDS | {IntegrityState.kind}


def _alert_lines(events: tuple) -> list[str]:
    """The alerts and the integrity state's changes."""
    return [
        json.dumps(_canon(e.to_dict()), sort_keys=True) for e in events if e.kind in GOLDEN_KINDS
    ]


def test_every_fixture_has_a_golden_and_a_bound():
    names = {f.name for f in list_fixtures(FIXTURES)}
    assert names == set(BOUNDS_S) | set(CLEAN)


@pytest.mark.parametrize("method", ["kinematic", "regression"])
@pytest.mark.parametrize("name", sorted(BOUNDS_S))
def test_attack_is_detected_within_its_bound(name, method):
    fixture = find_fixture(name, FIXTURES)
    events = _run(name, method)
    onset = fixture.attack_start
    alarms = [e for e in events if isinstance(e, SpoofingDetected)]
    assert alarms, f"{name} not detected by {method}"
    assert alarms[0].time >= onset, "alarm before the attack: a false alarm"
    bound = BOUNDS_S[name][0 if method == "kinematic" else 1]
    assert alarms[0].time - onset <= bound
    assert alarms[0].distance_m > 15.0 and alarms[0].method == method


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", sorted(CONSISTENCY_BOUNDS_S))
def test_consistency_detector_meets_the_targets(name, method):
    fixture = find_fixture(name, FIXTURES)
    alarms = [e for e in _run(name, method, "consistency") if isinstance(e, SpoofingDetected)]
    assert alarms and alarms[0].time >= fixture.attack_start
    assert alarms[0].time - fixture.attack_start <= CONSISTENCY_BOUNDS_S[name]
    assert alarms[0].detector == "consistency" and alarms[0].test


def _truth(fixture, column: str, time: float) -> float:
    """The simulator's truth (1 Hz rows), linearly interpolated to ``time``; courses unwrapped."""
    truth = fixture.meta["truth"]
    rows = np.array(truth["rows"])
    values = rows[:, truth["fields"].index(column)]
    if column == "course_deg":
        return float(np.interp(time, rows[:, 0], np.degrees(np.unwrap(np.radians(values))))) % 360
    return float(np.interp(time, rows[:, 0], values))


def _wrap_deg(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


def _first_alarm(name: str, method: str, detector: str = "consistency") -> SpoofingDetected:
    return next(e for e in _run(name, method, detector) if isinstance(e, SpoofingDetected))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["attack_turn"])
def test_a_turn_alarm_under_consistency_says_the_car_turns_and_by_how_much(name, method):
    """GPS shows the car's turn mirrored about the road line: it turns the other way, by as much."""
    fixture = find_fixture(name, FIXTURES)
    params = fixture.meta["attack"]["params"]
    alarm = _first_alarm(name, method)
    what = alarm.disagreement
    assert alarm.test == "course" and what.manoeuvre == f"turning {params['true_turn']}"
    assert what.gps_course_deg is not None and what.car_course_deg is not None
    # The 1 Hz truth, interpolated through a tightening turn, runs ahead of it by a degree or so;
    # the receiver's course has noise of about 1 deg at this speed (0.08 m/s of Doppler velocity
    # across 5-6 m/s).
    truth_deg = _truth(fixture, "course_deg", alarm.time)
    assert abs(_wrap_deg(what.car_course_deg - truth_deg)) < 3.0
    road_deg = heading_to_course_deg(params["line_heading_rad"])
    mirrored_by_deg = _wrap_deg(2.0 * (road_deg - truth_deg))  # GPS's course less the car's
    assert what.course_difference_deg == pytest.approx(mirrored_by_deg, abs=4.0)
    assert what.course_difference_deg == pytest.approx(
        _wrap_deg(what.gps_course_deg - what.car_course_deg), abs=1e-9
    )
    text = explain(alarm)
    assert f"by {abs(what.course_difference_deg):.0f}° to the left" in text
    assert text.endswith(
        f"while the car turns right (course test: {alarm.statistic:.1f} against "
        f"a gate of {alarm.gate:.1f})"
    )


@pytest.mark.parametrize("detector", ["paper", "consistency"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["attack_jump"])
def test_a_jump_alarm_is_the_jump_in_metres(name, method, detector):
    fixture = find_fixture(name, FIXTURES)
    alarm = _first_alarm(name, method, detector)
    what = alarm.disagreement
    assert alarm.test in ("distance", "position") and what.manoeuvre == "straight"
    # The receiver's noise and the reconstruction's error are each well under a metre here.
    assert what.position_offset_m == pytest.approx(
        fixture.meta["attack"]["params"]["jump_m"], abs=2.0
    )
    assert (what.gps_course_deg, what.gps_speed_mps, what.clock_offset_s) == (None, None, None)
    assert f"GPS is {what.position_offset_m:.1f} m from " in explain(alarm)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["attack_freeze"])
def test_a_frozen_gps_under_consistency_is_a_speed_in_m_s(name, method):
    """The freeze repeats the last fix with speed 0: the car's speed is the truth's."""
    fixture = find_fixture(name, FIXTURES)
    alarm = _first_alarm(name, method)
    what = alarm.disagreement
    assert alarm.test == "speed" and what.gps_speed_mps == 0.0
    assert what.car_speed_mps == pytest.approx(_truth(fixture, "speed_mps", alarm.time), abs=0.3)
    assert what.speed_difference_mps == pytest.approx(-what.car_speed_mps, abs=1e-9)
    assert f"the GPS speed (0.0 m/s) differs from the car's ({what.car_speed_mps:.1f} m/s)" in (
        explain(alarm)
    )


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["attack_drift"])
def test_a_drift_under_consistency_is_a_course_to_the_left(name, method):
    """GPS drifts at 3 m/s to the left of the car: its course is atan(3 / v) to the left."""
    fixture = find_fixture(name, FIXTURES)
    params = fixture.meta["attack"]["params"]
    alarm = _first_alarm(name, method)
    what = alarm.disagreement
    speed_mps = _truth(fixture, "speed_mps", alarm.time)
    expected_deg = -math.degrees(math.atan2(params["drift_mps"], speed_mps))
    assert alarm.test == "course" and what.manoeuvre == "straight"
    assert what.course_difference_deg == pytest.approx(expected_deg, abs=2.0)
    assert "° to the left while the car drives straight" in explain(alarm)


@pytest.mark.parametrize("detector", ["paper", "consistency"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", CLEAN)
def test_clean_drive_raises_no_alarm(name, method, detector):
    events = _run(name, method, detector)
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    summary = events[-1]
    assert summary.counts["bad_inputs"] == 0
    assert summary.reconstruction_error_m["max"] < 15.0


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_dropout_is_lost_and_restored_with_reconstructed_positions(detector):
    fixture = find_fixture("dropout_30s", FIXTURES)
    events = list(_run("dropout_30s", "kinematic", detector, positions=True))
    kinds = [e.kind for e in events if e.kind in ALERT_KINDS]
    assert kinds == ["gps_lost", "gps_restored"]
    lost = next(e for e in events if e.kind == "gps_lost")
    restored = next(e for e in events if e.kind == "gps_restored")
    assert lost.time - fixture.attack_start == pytest.approx(3.0, abs=0.3)
    assert restored.outage_s == pytest.approx(30.0, abs=0.5)
    backup = [e for e in events if e.kind == "position" and e.source == "reconstructed"]
    assert len(backup) == pytest.approx(restored.time - lost.time, abs=1.5)
    # Where the backup said the car was, against the simulator's truth (1 Hz rows, interpolated).
    rows = np.array(fixture.meta["truth"]["rows"])
    errors = [
        geodesic_distance_m(
            p.lat,
            p.lon,
            float(np.interp(p.time, rows[:, 0], rows[:, 1])),
            float(np.interp(p.time, rows[:, 0], rows[:, 2])),
        )
        for p in backup
    ]
    assert len(errors) >= 25 and max(errors) < 10.0


@pytest.mark.parametrize("detector", ["paper", "consistency"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", sorted(set(BOUNDS_S) | set(CLEAN)))
def test_alert_events_match_the_golden_file(name, method, detector):
    path = GOLDEN / (
        f"{name}.{method}.jsonl" if detector == "paper" else f"{name}.{method}.{detector}.jsonl"
    )
    lines = _alert_lines(_run(name, method, detector))
    if os.environ.get("CANSPOOFD_UPDATE_GOLDEN"):
        path.write_text("".join(line + "\n" for line in lines))
    assert path.exists(), f"no golden file {path}: see this module's docstring"
    assert lines == path.read_text().splitlines()
