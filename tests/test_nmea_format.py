"""core.nmea's formatter: the fields NMEA writes, and sentences pynmea2 renders and reads back."""

from __future__ import annotations

import pynmea2
import pytest

from canspoofd.core.nmea import (
    NmeaParser,
    format_coordinate,
    format_ddmmyy,
    format_fix,
    format_no_fix,
    format_sentence,
    format_time_of_day,
    parse_ddmmyy,
    parse_time_of_day,
)
from canspoofd.errors import NmeaRejected

UTC = 1767225600.0  # 2026-01-01T00:00:00Z


@pytest.mark.parametrize(
    ("degrees", "is_lat", "expected"),
    [
        (42.5, True, ("4230.00000", "N")),
        (-33.8688, True, ("3352.12800", "S")),
        (-83.25, False, ("08315.00000", "W")),
        (7.0, False, ("00700.00000", "E")),
        (0.0, True, ("0000.00000", "N")),
        # 59.9999994 minutes round to 60.00000: carried into the degrees.
        (41.99999999, True, ("4200.00000", "N")),
    ],
)
def test_coordinate_is_degrees_and_decimal_minutes(degrees, is_lat, expected):
    assert format_coordinate(degrees, is_lat) == expected


def test_time_and_date_fields_read_back():
    utc = UTC + 13 * 3600 + 5 * 60 + 9.47
    assert format_time_of_day(utc) == "130509.47"
    assert format_ddmmyy(utc) == "010126"
    tod = parse_time_of_day(format_time_of_day(utc))
    assert tod.seconds == pytest.approx(13 * 3600 + 5 * 60 + 9.47)
    assert parse_ddmmyy(format_ddmmyy(utc)).isoformat() == "2026-01-01"


def test_sentences_carry_pynmea2s_checksum():
    # The example GGA of the NMEA 0183 references (gpsd's "NMEA revealed", among others).
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert format_sentence(body) == f"${body}*47"
    for line in format_fix(UTC, 42.3, -83.23, speed_mps=5.0, course_deg=370.0, talker="GN"):
        msg = pynmea2.parse(line, check=True)
        assert msg.talker == "GN" and line.startswith("$GN")
    rmc, gga = format_fix(UTC, 42.3, -83.23, speed_mps=5.0, course_deg=370.0, mode="E")
    assert rmc.split(",")[8] == "10.0" and rmc.split(",")[12].startswith("E*")  # course mod 360
    assert gga.split(",")[6] == "6"  # dead reckoning


def test_a_fix_reads_back_through_the_parser():
    parser = NmeaParser()
    rmc, gga = format_fix(UTC + 0.2, -33.8688, 151.2093, speed_mps=12.0, course_deg=271.5)
    assert parser.feed(gga) is None  # GGA comes with the RMC of its epoch
    fix = parser.feed(rmc)
    assert fix is not None and fix.time == pytest.approx(UTC + 0.2)
    assert (fix.lat_deg, fix.lon_deg) == pytest.approx((-33.8688, 151.2093), abs=2e-7)
    assert fix.speed_mps == pytest.approx(12.0, abs=0.005)
    assert fix.course_deg == 271.5 and fix.satellites == 9 and fix.hdop == 0.9


def test_no_fix_sentences_are_no_fix_to_the_parser():
    parser = NmeaParser()
    for line in format_no_fix(UTC):
        pynmea2.parse(line, check=True)
        with pytest.raises(NmeaRejected) as caught:
            parser.feed(line)
        assert caught.value.reason == "no_fix"
