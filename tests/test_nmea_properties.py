"""Property tests of the NMEA parser: a spoofer writes every field; the parser counts or fixes."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from canspoofd.core.nmea import (
    KNOTS_TO_MPS,
    MAX_HDOP,
    MAX_QUALITY,
    MAX_SATELLITES,
    MAX_SPEED_KNOTS,
    NmeaParser,
    format_fix,
    format_sentence,
)
from canspoofd.errors import NmeaRejected
from canspoofd.model.samples import GpsFix

HOSTILE = st.sampled_from(
    [
        "",
        "nan",
        "NaN",
        "inf",
        "-inf",
        "1e999",
        "-1",
        "-0",
        "0",
        "1e3",
        "360",
        "360.1",
        "99.99",
        "100",
        "0.0",
        "1_0",
        " 1",
        "0x10",
        "235960",
        "235960.5",
        "120060",
        "240000",
        "4260.0",
        "9000.0",
        "9000.1",
        "18000.0",
        "18000.1",
        "00000.0",
        "A",
        "V",
        "N",
        "S",
        "E",
        "W",
        "X",
        "310226",
        "290225",
        "010100",
        "991231",
        "9999",
        "\x00",
        "é",
    ]
)
FIELD_TEXT = st.text(
    st.characters(min_codepoint=32, max_codepoint=126, exclude_characters=",*$!"), max_size=10
)


TIME = st.builds(
    lambda h, m, s, c: f"{h:02d}{m:02d}{s:02d}.{c:02d}",
    st.integers(0, 23),
    st.integers(0, 59),
    st.integers(0, 60),
    st.integers(0, 99),
)
LAT = st.builds(lambda d, m: f"{d:02d}{m:08.5f}", st.integers(0, 90), st.floats(0.0, 59.99999))
LON = st.builds(lambda d, m: f"{d:03d}{m:08.5f}", st.integers(0, 180), st.floats(0.0, 59.99999))
NUMBER = st.builds(lambda v: f"{v:.2f}", st.floats(0.0, 1200.0))
DDMMYY = st.builds(
    lambda d, m, y: f"{d:02d}{m:02d}{y:02d}",
    st.integers(1, 31),
    st.integers(1, 12),
    st.integers(0, 99),
)
DIGITS2 = st.builds(lambda v: f"{v:02d}", st.integers(0, 99))


def _sentence(name: str, *fields: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    """A plausible sentence with up to three of its fields replaced by hostile or arbitrary text."""
    hostile = st.one_of(HOSTILE, FIELD_TEXT)
    replaced = st.dictionaries(st.integers(0, len(fields) - 1), hostile, max_size=3)
    return st.tuples(st.tuples(*fields), replaced).map(
        lambda both: name + "," + ",".join(both[1].get(n, text) for n, text in enumerate(both[0]))
    )


HEMI_NS, HEMI_EW = st.sampled_from("NS"), st.sampled_from("EW")
RMC = _sentence(
    "GPRMC",
    TIME,
    st.just("A"),
    LAT,
    HEMI_NS,
    LON,
    HEMI_EW,
    NUMBER,
    NUMBER,
    DDMMYY,
    st.just(""),
    st.just(""),
    st.sampled_from("ADEN"),
)
GGA = _sentence(
    "GPGGA",
    TIME,
    LAT,
    HEMI_NS,
    LON,
    HEMI_EW,
    st.builds(str, st.integers(0, 9)),
    DIGITS2,
    NUMBER,
    st.just("0.0,M,0.0,M,,"),
)
ZDA = _sentence(
    "GPZDA", TIME, DIGITS2, DIGITS2, st.builds(str, st.integers(1999, 2100)), st.just("00,00")
)
OTHER = st.sampled_from(
    [
        "GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1",
        "GPVTG,90.0,T,,M,19.44,N,36.0,K,A",
        "GPGLL,4217.5847,N,08313.8000,W,120000.00,A,A",
        "PUBX,00,120000.00",
    ]
)
SENTENCE = st.one_of(RMC, GGA, ZDA, OTHER).map(format_sentence)
RECEIVED = st.none() | st.floats(min_value=946684800.0, max_value=4102444800.0)  # 2000 .. 2100


def _assert_sane(fix: GpsFix) -> None:
    assert math.isfinite(fix.time) and fix.utc_time is not None and math.isfinite(fix.utc_time)
    assert -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0
    assert fix.speed_mps is None or 0.0 <= fix.speed_mps <= MAX_SPEED_KNOTS * KNOTS_TO_MPS
    assert fix.course_deg is None or 0.0 <= fix.course_deg <= 360.0
    assert fix.hdop is None or 0.0 < fix.hdop <= MAX_HDOP
    assert fix.satellites is None or 0 <= fix.satellites <= MAX_SATELLITES
    assert fix.quality is None or 1 <= fix.quality <= MAX_QUALITY


def _feed_all(parser: NmeaParser, lines: list[str], received: float | None) -> list[GpsFix]:
    fixes = []
    for n, line in enumerate(lines):
        try:
            fix = parser.feed(line, received=None if received is None else received + n)
        except NmeaRejected:
            fix = None
        if fix is not None:
            _assert_sane(fix)
            fixes.append(fix)
        # Every sentence has exactly one outcome.
        assert (
            parser.sentences
            == n + 1
            == parser.fixes + sum(parser.rejected.values()) + sum(parser.consumed.values())
        )
    return fixes


@settings(max_examples=300, deadline=None)
@given(st.lists(st.text(max_size=120), max_size=20), RECEIVED)
def test_arbitrary_text_is_only_ever_rejected_or_consumed(lines, received):
    _feed_all(NmeaParser(), lines, received)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.text(st.characters(min_codepoint=1, max_codepoint=255), max_size=80), max_size=20),
    RECEIVED,
)
def test_arbitrary_bodies_with_a_valid_checksum_never_raise_anything_else(bodies, received):
    _feed_all(NmeaParser(), [format_sentence(body) for body in bodies], received)


@settings(max_examples=500, deadline=None)
@given(st.lists(SENTENCE, min_size=1, max_size=20), RECEIVED)
def test_sentences_with_arbitrary_field_values_give_only_finite_in_range_fixes(lines, received):
    parser = NmeaParser()
    fixes = _feed_all(parser, lines, received)
    assert parser.fixes == len(fixes)


@settings(max_examples=500, deadline=None)
@given(
    centiseconds=st.integers(
        min_value=94668480000, max_value=410244479999
    ),  # 2000-01-01 .. 2099-12-31
    lat=st.floats(min_value=-90.0, max_value=90.0),
    lon=st.floats(min_value=-180.0, max_value=180.0),
    speed=st.floats(min_value=0.0, max_value=500.0),
    course=st.floats(min_value=0.0, max_value=359.9),
)
def test_a_formatted_fix_parses_back_to_the_same_position_and_time(
    centiseconds, lat, lon, speed, course
):
    utc = centiseconds / 100
    parser = NmeaParser()
    rmc, gga = format_fix(utc, lat, lon, speed_mps=speed, course_deg=course)
    fix = parser.feed(rmc)
    assert parser.feed(gga) is None
    assert fix is not None and abs(fix.lat_deg - lat) <= 1e-6 and abs(fix.lon_deg - lon) <= 1e-6
    assert round(fix.time * 100) == centiseconds
    assert fix.speed_mps is not None and abs(fix.speed_mps - speed) <= 0.005 * KNOTS_TO_MPS + 1e-9
