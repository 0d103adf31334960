"""Events serialise to strict JSON: one object a line, no NaN or Infinity, ever."""

from __future__ import annotations

import json
import math

import pytest

from canspoofd.model.events import Disagreement, SpoofingDetected, Summary


def _strict(text: str) -> object:
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_figure_is_null_in_the_json(value):
    summary = Summary(
        time=value, counts={"fixes": 3}, reconstruction_error_m={"mean": value, "max": 1.5}
    )
    body = _strict(summary.to_json())
    assert body == {
        "event": "summary",
        "time": None,
        "counts": {"fixes": 3},
        "reconstruction_error_m": {"mean": None, "max": 1.5},
        "calibration": {},
        "state": "UNKNOWN",
    }


def test_an_alarm_says_what_disagreed_in_named_units_and_null_where_it_compares_nothing():
    alarm = SpoofingDetected(
        time=1.0,
        test="course",
        disagreement=Disagreement(
            manoeuvre="turning right",
            gps_course_deg=264.1,
            car_course_deg=275.96,
            course_difference_deg=-11.86,
            clock_offset_s=math.nan,
        ),
    )
    body = _strict(alarm.to_json())
    assert isinstance(body, dict)
    assert body["disagreement"] == {
        "manoeuvre": "turning right",
        "position_offset_m": None,
        "gps_speed_mps": None,
        "car_speed_mps": None,
        "speed_difference_mps": None,
        "gps_course_deg": 264.1,
        "car_course_deg": 275.96,
        "course_difference_deg": -11.86,
        "clock_offset_s": None,
    }
    # Every figure's name carries its unit.
    units = ("_m", "_mps", "_deg", "_s")
    assert all(k == "manoeuvre" or k.endswith(units) for k in body["disagreement"])
