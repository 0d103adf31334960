"""The terminal's alarm text: what disagreed, in words and units, and what the car was doing."""

from __future__ import annotations

import json
import re

import pytest

from canspoofd.core.estimator.consistency import WINDOWED
from canspoofd.core.paper.detector import PaperDetector
from canspoofd.model.events import (
    ClearReason,
    Disagreement,
    LatLon,
    SpoofingCleared,
    SpoofingDetected,
    Summary,
)
from canspoofd.sinks.human import POSITION_TESTS, WINDOW_TESTS, explain, format_event, plural
from conftest import REPO

T0 = 1767225600.0
# A figure with its unit: metres, m/s, degrees or seconds.
UNIT = re.compile(r"\d(?:\.\d+)? ?(?:m/s|m|°|s)(?=[\s,;)]|$)")
# Every test the detectors name: the paper's, and the consistency tests with their windows.
TESTS = (
    "distance",
    "position",
    "horizon",
    "speed",
    "course",
    "clock",
    *(f"{name}_window" for name in WINDOWED),
)
EVERYTHING = Disagreement(
    manoeuvre="turning left",
    position_offset_m=6.0,
    gps_speed_mps=0.0,
    car_speed_mps=8.4,
    speed_difference_mps=-8.4,
    gps_course_deg=341.0,
    car_course_deg=270.0,
    course_difference_deg=71.0,
    clock_offset_s=2.0,
)


def _alarm(
    test: str,
    statistic: float,
    gate: float,
    disagreement: Disagreement = EVERYTHING,
    distance_m: float = 1.1,
) -> SpoofingDetected:
    return SpoofingDetected(
        time=T0 + 66.6,
        gps=LatLon(42.299986, -83.228456),
        reconstructed=LatLon(42.299994, -83.228464),
        distance_m=distance_m,
        method="kinematic",
        detector="consistency",
        test=test,
        statistic=statistic,
        gate=gate,
        disagreement=disagreement,
    )


def test_a_course_alarm_says_by_how_many_degrees_while_the_car_turns():
    line = format_event(_alarm("course", 99.7, 28.4), start_time=T0)
    assert line == (
        "00:01:06.60 UTC (+  66.6 s)  SPOOFING DETECTED: the GPS course (341°) differs from the "
        "car's (270°) by 71° to the right while the car turns left "
        "(course test: 99.7 against a gate of 28.4)"
    )


def test_the_papers_alarm_is_in_metres():
    what = Disagreement(manoeuvre="straight", position_offset_m=34.2)
    alarm = _alarm("distance", 34.2, 15.0, what, distance_m=34.2)
    assert explain(alarm) == (
        "GPS is 34.2 m from the car's dead-reckoned position while the car drives straight "
        "(distance test: 34.2 m against a threshold of 15.0 m)"
    )


def test_a_speed_and_a_clock_alarm_are_in_m_s_and_seconds():
    stopped = Disagreement(
        manoeuvre="stopped", gps_speed_mps=4.0, car_speed_mps=0.0, speed_difference_mps=4.0
    )
    assert explain(_alarm("speed", 1600.0, 28.4, stopped)).startswith(
        "the GPS speed (4.0 m/s) differs from the car's (0.0 m/s) by 4.0 m/s "
        "while the car is stopped (speed test:"
    )
    behind = Disagreement(clock_offset_s=-1.5)
    assert explain(_alarm("clock", 36.0, 28.4, behind)) == (
        "the receiver's clock jumped 1.5 s behind the receive clock "
        "(clock test: 36.0 against a gate of 28.4)"
    )


def test_a_window_alarm_says_what_kept_differing_and_its_sum():
    text = explain(_alarm("course_window", 45.0, 30.0))
    assert text.startswith("the GPS course (341°) kept differing from the car's (270°) by 71°")
    assert text.endswith("(course_window test: a sum of 45.0 against a gate of 30.0)")
    drift = explain(_alarm("position_window", 45.0, 30.0))
    assert drift.startswith("GPS kept drifting from where the car's motion puts it, 6.0 m away")


def test_every_test_a_detector_names_has_its_own_sentence_in_units():
    assert PaperDetector.__dataclass_fields__["test"].default == "distance"
    assert set(WINDOW_TESTS) == {f"{name}_window" for name in WINDOWED}
    assert set(POSITION_TESTS) < set(TESTS)
    sentences = {name: explain(_alarm(name, 50.0, 10.0)) for name in TESTS}
    assert len(set(sentences.values())) == len(TESTS)
    for text in sentences.values():
        assert "failed the" not in text and UNIT.search(text), text
    # A test with no words here, or a window whose test had no residual on the fix: still metres.
    assert explain(_alarm("made_up", 50.0, 10.0, Disagreement())) == (
        "GPS failed the made_up test, 1.1 m from the car's estimate "
        "(made_up test: 50.0 against a gate of 10.0)"
    )
    assert "failed the speed_window test, 1.1 m" in explain(
        _alarm("speed_window", 50.0, 10.0, Disagreement(manoeuvre="straight"))
    )


@pytest.mark.parametrize("path", sorted((REPO / "tests" / "golden").glob("*.jsonl")))
def test_every_golden_alarm_reads_in_units_with_what_the_car_did(path):
    for line in path.read_text().splitlines():
        body = json.loads(line)
        if body.pop("event") != "spoofing_detected":
            continue
        alarm = SpoofingDetected(
            **{
                **body,
                "gps": LatLon(**body["gps"]),
                "reconstructed": LatLon(**body["reconstructed"]),
                "disagreement": Disagreement(**body["disagreement"]),
            }
        )
        text = explain(alarm)
        assert UNIT.search(text) and " while the car " in text, text
        assert "failed the" not in text, text


def test_counts_are_singular_and_plural():
    assert [plural(1, "alert"), plural(2, "alert"), plural(1, "fix", "fixes")] == [
        "1 alert",
        "2 alerts",
        "1 fix",
    ]
    summary = Summary(
        time=T0,
        counts={"frames": 1, "fixes": 2, "alerts": 1, "bad_inputs": 0},
        reconstruction_error_m={"mean": 0.5, "max": None},
    )
    text = format_event(summary)
    assert "1 frame, 0 samples, 2 fixes, 0 bad inputs, 1 alert;" in text
    assert "mean 0.50 m, max n/a" in text
    cleared = SpoofingCleared(time=T0, distance_m=2.7)
    assert "spoofing cleared: GPS agrees with the car again (2.7 m" in format_event(cleared)
    lost = SpoofingCleared(
        time=T0,
        distance_m=20.3,
        reason=ClearReason(cause="reconstruction_lost", can_outage_s=7.06),
    )
    text = format_event(lost)
    assert "alarm ended: CAN was silent 7.1 s" in text and "agrees" not in text
    assert "trusted as at start-up (20.3 m from the dead reckoning)" in text
    stepped = SpoofingCleared(
        time=T0, distance_m=0.7, reason=ClearReason(cause="reconstruction_lost")
    )
    text = format_event(stepped)
    assert "alarm ended: the CAN log's clock stepped and the pose started again" in text
    assert "silent" not in text and "agrees" not in text
