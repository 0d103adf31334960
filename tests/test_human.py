"""The terminal's alarm text: what disagreed, in words and units, for every test a detector has."""

from __future__ import annotations

import json
import re

import pytest

from canspoofd.core.estimator.consistency import WINDOWED
from canspoofd.core.paper.detector import PaperDetector
from canspoofd.model.events import LatLon, SpoofingCleared, SpoofingDetected, Summary
from canspoofd.sinks.human import SINGLE_FIX_TESTS, WINDOW_TESTS, explain, format_event, plural
from conftest import REPO

T0 = 1767225600.0


def _alarm(test: str, statistic: float, gate: float, distance_m: float = 1.1) -> SpoofingDetected:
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
    )


def test_a_course_alarm_says_what_disagreed_and_by_how_many_sigma():
    line = format_event(_alarm("course", 99.7, 28.4), start_time=T0)
    assert "(+  66.6 s)  SPOOFING DETECTED: GPS course differs from the car's heading" in line
    assert "by 10.0 sigma of the expected error, over the gate of 5.3 sigma" in line
    assert "GPS is 1.1 m from the car's estimate" in line
    assert "(test course: 99.7 against a gate of 28.4)" in line


def test_the_papers_alarm_is_in_metres():
    alarm = _alarm("distance", 34.2, 15.0, distance_m=34.2)
    assert explain(alarm) == (
        "GPS is 34.2 m from the car's dead-reckoned position, over the 15.0 m threshold"
    )


def test_a_window_alarm_says_how_far_over_its_gate():
    text = explain(_alarm("position_window", 45.0, 30.0, distance_m=6.0))
    assert text.startswith("GPS position kept drifting from the car's estimate")
    assert "1.5 times what the noise allows; GPS is 6.0 m" in text


def test_every_test_a_detector_names_has_its_own_sentence():
    assert PaperDetector.__dataclass_fields__["test"].default == "distance"
    assert set(WINDOW_TESTS) == {f"{name}_window" for name in WINDOWED}
    names = ["distance", *SINGLE_FIX_TESTS, *WINDOW_TESTS]
    sentences = {name: explain(_alarm(name, 50.0, 10.0)) for name in names}
    assert len(set(sentences.values())) == len(names)
    assert not any("failed the" in text for text in sentences.values())
    assert "failed the made_up test" in explain(_alarm("made_up", 50.0, 10.0))


@pytest.mark.parametrize("path", sorted((REPO / "tests" / "golden").glob("*.jsonl")))
def test_every_golden_alarm_reads_in_units(path):
    for line in path.read_text().splitlines():
        body = json.loads(line)
        if body["event"] != "spoofing_detected":
            continue
        body.pop("event")
        alarm = SpoofingDetected(
            **{
                **body,
                "gps": LatLon(**body["gps"]),
                "reconstructed": LatLon(**body["reconstructed"]),
            }
        )
        text = explain(alarm)
        assert re.search(r"\d+\.\d (m|sigma)\b", text), text
        assert "failed the" not in text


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
