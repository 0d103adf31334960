"""gpsd's TPV reports to fixes: every field hostile, held to the NMEA parser's ranges."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from canspoofd.core.tpv import MAX_SPEED_MPS, fix_from_tpv
from canspoofd.errors import NmeaRejected

TPV = {
    "class": "TPV",
    "mode": 3,
    "status": 1,
    "time": "2026-01-01T00:00:01.500Z",
    "lat": 42.3,
    "lon": -83.2,
    "speed": 10.0,
    "track": 90.0,
}


def test_a_3d_fix_is_a_fix_on_the_receive_clock_with_the_receivers_utc():
    fix = fix_from_tpv(TPV, 1000.0)
    assert fix is not None
    assert (fix.time, fix.lat_deg, fix.lon_deg, fix.speed_mps, fix.course_deg) == (
        1000.0,
        42.3,
        -83.2,
        10.0,
        90.0,
    )
    assert fix.utc_time == 1767225601.5 and fix.quality == 1


@pytest.mark.parametrize("mode", [0, 1])
def test_no_fix_is_none(mode):
    assert fix_from_tpv({**TPV, "mode": mode}, 1.0) is None


def test_position_only_and_dead_reckoning():
    fix = fix_from_tpv(
        {k: v for k, v in TPV.items() if k not in ("speed", "track")} | {"status": 5}, 1.0
    )
    assert fix is not None and fix.speed_mps is None and fix.course_deg is None
    assert fix.quality == 6  # GGA's dead reckoning: a fix its receiver does not vouch for


@pytest.mark.parametrize(
    "field, value",
    [
        ("lat", 91.0),
        ("lon", -180.5),
        ("lat", math.nan),
        ("lon", math.inf),
        ("lat", "42.3"),
        ("lat", True),
        ("speed", MAX_SPEED_MPS + 1.0),
        ("speed", -1.0),
        ("track", 360.0),
        ("mode", 4),
        ("mode", True),
        ("status", 9),
        ("time", "2026-01-01T00:00:01"),
        ("time", "yesterday Z"),
        ("time", None),
    ],
)
def test_a_hostile_field_is_a_counted_rejection(field, value):
    with pytest.raises(NmeaRejected) as caught:
        fix_from_tpv({**TPV, field: value}, 1.0)
    assert caught.value.reason == "out_of_range"


def test_a_fix_without_a_position_is_rejected():
    with pytest.raises(NmeaRejected):
        fix_from_tpv({k: v for k, v in TPV.items() if k != "lat"}, 1.0)


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=30),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=8,
)


@given(st.dictionaries(st.sampled_from([*TPV, "x"]), JSON, max_size=9))
def test_any_report_is_a_fix_none_or_a_rejection(report):
    try:
        fix = fix_from_tpv(report, 1.0)
    except NmeaRejected:
        return
    if fix is not None:
        assert math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)
        assert fix.utc_time is not None and math.isfinite(fix.utc_time)


def test_the_engine_counts_every_report_once(demo_profile):
    from canspoofd.core.decode import FrameDecoder
    from canspoofd.core.engine import Engine

    engine = Engine(profile=demo_profile, decoder=FrameDecoder(demo_profile))
    engine.feed_tpv({**TPV, "mode": 1}, 1767225600.0)
    engine.feed_tpv({**TPV, "lat": 99.0}, 1767225600.5)
    engine.feed_tpv(TPV, 1767225601.0)
    assert engine.counts["gpsd_reports"] == 3 and engine.counts["fixes"] == 1
    assert engine.counts["gpsd_no_fix"] == 1 and engine.counts["gpsd_out_of_range"] == 1
    assert engine.bad_inputs == 1 and engine.unaccounted()["reports"] == 0
