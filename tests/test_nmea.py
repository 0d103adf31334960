import pytest

from canspoofd.errors import NmeaRejected
from canspoofd.nmea import NmeaParser, format_fix, format_sentence

RMC = "$GPRMC,161448.29,A,3743.25986,N,12228.33832,W,15.21,1.9,020818,,,A*44"
GGA = "$GPGGA,161448.29,3743.25986,N,12228.33832,W,1,09,0.9,33.4,M,-25.0,M,,*64"


def test_rmc_gives_position_time_speed_course():
    parser = NmeaParser()
    assert parser.feed(GGA) is None
    fix = parser.feed(RMC)
    assert fix is not None
    assert fix.lat_deg == pytest.approx(37.0 + 43.25986 / 60)
    assert fix.lon_deg == pytest.approx(-(122.0 + 28.33832 / 60))
    assert fix.time == pytest.approx(1533226488.29)  # 2018-08-02 16:14:48.29 UTC
    assert fix.speed_mps == pytest.approx(15.21 * 1852 / 3600)
    assert fix.course_deg == pytest.approx(1.9)
    assert (fix.quality, fix.satellites, fix.hdop) == (1, 9, 0.9)


def test_receive_time_overrides_receiver_time():
    fix = NmeaParser().feed(RMC, received=1000.5)
    assert fix is not None and fix.time == 1000.5 and fix.utc_time == pytest.approx(1533226488.29)


@pytest.mark.parametrize("line,reason", [
    ("$GPRMC,,V,,,,,,,,,,N*53", "no_fix"),
    (format_sentence("GPRMC,120000.00,V,,,,,,,010126,,,N"), "no_fix"),
    (format_sentence("GPGGA,120000.00,,,,,0,00,99.9,,M,,M,,"), "no_fix"),
    (RMC[:-2] + "45", "bad_checksum"),
    ("garbage", "parse_error"),
    ("", "empty"),
])
def test_bad_and_no_fix_sentences_are_counted_never_positions(line, reason):
    parser = NmeaParser()
    with pytest.raises(NmeaRejected) as info:
        parser.feed(line)
    assert info.value.reason == reason
    assert parser.rejected[reason] == 1


def test_no_fix_never_becomes_0_0():
    # pynmea2 reports the empty coordinates of a no-fix RMC as 0.0/0.0; we must not.
    parser = NmeaParser()
    for line in ["$GPRMC,,V,,,,,,,,,,N*53", format_sentence("GPRMC,120000.00,A,,,,,,,010126,,,A")]:
        with pytest.raises(NmeaRejected):
            parser.feed(line)


def test_other_sentences_are_ignored_not_rejected():
    parser = NmeaParser()
    assert parser.feed("$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39") is None
    assert parser.ignored == 1 and not parser.rejected


def test_format_fix_round_trips():
    lines = format_fix(1767225600.25, -33.8688, 151.2093, speed_mps=13.0, course_deg=271.5)
    parser = NmeaParser()
    fixes = [parser.feed(line) for line in lines]
    fix = fixes[0]
    assert fix is not None and fixes[1] is None
    assert fix.lat_deg == pytest.approx(-33.8688, abs=1e-7)
    assert fix.lon_deg == pytest.approx(151.2093, abs=1e-7)
    assert fix.time == pytest.approx(1767225600.25)
    assert fix.speed_mps == pytest.approx(13.0, abs=0.01)
    assert fix.course_deg == pytest.approx(271.5)
