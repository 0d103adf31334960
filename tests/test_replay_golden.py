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
import os

import numpy as np
import pytest

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.data import find_fixture, list_fixtures
from canspoofd.model.events import ALERT_KINDS, SpoofingDetected
from canspoofd.model.geo import geodesic_distance_m
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import replay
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
# The consistency detector, same methods: the targets (turn <= 5 s; jump, freeze, delay <= 3 s;
# the 3 m/s drift well inside the 1 m/s target of 15 s).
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


def _alert_lines(events: tuple) -> list[str]:
    return [
        json.dumps(_canon(e.to_dict()), sort_keys=True) for e in events if e.kind in ALERT_KINDS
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
