import pytest

from canspoofd.core.nmea import NmeaParser, format_fix, format_sentence
from canspoofd.errors import NmeaRejected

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


@pytest.mark.parametrize(
    "line,reason",
    [
        ("$GPRMC,,V,,,,,,,,,,N*53", "no_fix"),
        (format_sentence("GPRMC,120000.00,V,,,,,,,010126,,,N"), "no_fix"),
        (format_sentence("GPGGA,120000.00,,,,,0,00,99.9,,M,,M,,"), "no_fix"),
        (RMC[:-2] + "45", "bad_checksum"),
        ("garbage", "parse_error"),
        ("", "empty"),
    ],
)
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
    assert parser.consumed == {"gsa": 1} and not parser.rejected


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


def _rmc(
    time="120000.00",
    lat="4217.58470",
    ns="N",
    lon="08313.80000",
    ew="W",
    knots="19.44",
    course="90.0",
    date="010126",
    status="A",
):
    return format_sentence(
        f"GPRMC,{time},{status},{lat},{ns},{lon},{ew},{knots},{course},{date},,,A"
    )


def _gga(
    time="120000.00",
    lat="4217.58470",
    ns="N",
    lon="08313.80000",
    ew="W",
    quality="1",
    sats="09",
    hdop="0.9",
):
    return format_sentence(
        f"GPGGA,{time},{lat},{ns},{lon},{ew},{quality},{sats},{hdop},0.0,M,0.0,M,,"
    )


@pytest.mark.parametrize(
    "line",
    [
        _rmc(course="nan"),
        _rmc(course="inf"),
        _rmc(course="1e999"),
        _rmc(course="-0.1"),
        _rmc(course="360.1"),
        _rmc(knots="nan"),
        _rmc(knots="-1.0"),
        _rmc(knots="1000.1"),
        _rmc(knots="1e3"),
        _gga(hdop="nan"),
        _gga(hdop="inf"),
        _gga(hdop="1e200"),
        _gga(hdop="0.0"),
        _gga(hdop="100.0"),
        _gga(sats="100"),
        _gga(sats="nan"),
        _gga(sats="9.5"),
        _gga(quality="9"),
        _gga(quality="1.5"),
        _gga(quality="nan"),
        _rmc(lat="9100.00000"),
        _rmc(lon="18100.00000"),
        _rmc(lat="9000.00001"),
        _rmc(time="240000.00"),
        _rmc(time="126000.00"),
        _rmc(time="120060.00"),
        _rmc(date="320126"),
        _rmc(date="011326"),
    ],
)
def test_a_field_outside_what_it_can_hold_rejects_the_sentence(line):
    parser = NmeaParser()
    with pytest.raises(NmeaRejected) as info:
        parser.feed(line)
    assert info.value.reason == "out_of_range"
    assert parser.rejected == {"out_of_range": 1}


def test_a_rejected_gga_lends_no_quality_to_the_next_rmc():
    parser = NmeaParser()
    parser.feed(_gga(hdop="0.9"))
    with pytest.raises(NmeaRejected):
        parser.feed(_gga(hdop="nan"))
    fix = parser.feed(_rmc())
    assert fix is not None and (fix.quality, fix.satellites, fix.hdop) == (None, None, None)


@pytest.mark.parametrize(
    "line",
    [
        _rmc(ns="X"),
        _rmc(ns=""),
        _rmc(ew="N"),
        _rmc(ew="w"),
        _gga(ns="E"),
        _gga(ew="Q"),
        _rmc(lat="4260.00000"),
        _rmc(lon="08360.00000"),
        _gga(lat="4299.00000"),
    ],
)
def test_a_bad_hemisphere_or_minutes_of_60_is_no_position(line):
    # pynmea2 makes an unknown hemisphere 0.0 (the equator) and takes minutes up to 99.
    parser = NmeaParser()
    with pytest.raises(NmeaRejected) as info:
        parser.feed(line)
    assert info.value.reason == "out_of_range"


def test_the_leap_second_is_later_than_23_59_59_and_before_midnight():
    parser = NmeaParser()
    fixes = [
        parser.feed(_rmc(time=t, date=d))
        for t, d in [
            ("235959.00", "311216"),
            ("235959.80", "311216"),
            ("235959.999", "311216"),
            ("235960.00", "311216"),
            ("235960.80", "311216"),
            ("000000.00", "010117"),
        ]
    ]
    times = [fix.time for fix in fixes if fix is not None]
    assert len(times) == len(fixes)  # every one is a fix
    assert times == sorted(set(times))  # strictly increasing
    midnight = 1483228800.0  # 2017-01-01T00:00:00Z, after the leap second of 2016-12-31
    assert midnight - 1e-3 < times[3] < times[4] < midnight == times[5]
    with pytest.raises(NmeaRejected):  # second 60 exists only at 23:59
        parser.feed(_rmc(time="120060.00"))


def test_a_gga_only_receiver_gives_fixes_dated_by_zda():
    parser = NmeaParser()
    lines = [
        format_sentence("GPZDA,115959.80,01,01,2026,00,00"),
        _gga(time="115959.80"),
        _gga(time="120000.00", lat="4217.58480"),
        _gga(time="120000.20"),
    ]
    fixes = [parser.feed(line) for line in lines]
    assert fixes[:2] == [None, None]  # the first GGA cannot yet know that no RMC comes
    fix = fixes[2]
    assert fix is not None and fix.time == pytest.approx(1767268800.0)  # 2026-01-01T12:00:00Z
    assert (
        fix.lat_deg == pytest.approx(42 + 17.5848 / 60)
        and fix.speed_mps is None
        and fix.course_deg is None
    )
    assert (fix.quality, fix.satellites, fix.hdop) == (1, 9, 0.9)
    assert fixes[3] is not None and fixes[3].time == pytest.approx(1767268800.2)
    assert parser.consumed == {"zda": 1, "gga": 1} and parser.fixes == 2


def test_a_gga_only_receiver_without_a_date_is_dated_by_receive_time_live_rejected_in_replay():
    received = (
        1767225600.5  # 2026-01-01T00:00:00.5Z: the receiver's 00:00:00 is today's, not tomorrow's
    )
    live, replay = NmeaParser(), NmeaParser()
    assert live.feed(_gga(time="235959.80"), received=received - 0.2) is None
    fix = live.feed(_gga(time="000000.00"), received=received)
    assert fix is not None and fix.time == received and fix.utc_time == pytest.approx(1767225600.0)
    replay.feed(_gga(time="120000.00"))
    with pytest.raises(NmeaRejected) as info:
        replay.feed(_gga(time="120000.20"))
    assert info.value.reason == "no_date" and replay.rejected == {"no_date": 1}


@pytest.mark.parametrize("gga_first", [True, False])
def test_a_receiver_sending_rmc_and_gga_gives_one_fix_an_epoch_from_rmc(gga_first):
    parser = NmeaParser()
    fixes = []
    for tenth in range(10):
        epoch = [
            _rmc(time=f"1200{tenth // 5:02d}.{tenth % 5 * 20:02d}"),
            _gga(time=f"1200{tenth // 5:02d}.{tenth % 5 * 20:02d}"),
        ]
        for line in epoch[::-1] if gga_first else epoch:
            fixes.append(parser.feed(line))
    got = [f for f in fixes if f is not None]
    assert len(got) == 10 and all(f.speed_mps is not None for f in got)
    assert parser.consumed == {"gga": 10} and parser.sentences == 20 == parser.fixes + 10


def test_rmc_and_gga_past_midnight_take_the_next_day():
    parser = NmeaParser()
    parser.feed(format_sentence("GPZDA,235959.80,31,12,2026,00,00"))
    fixes = [parser.feed(_gga(time=t)) for t in ("235959.80", "000000.00", "000000.20")]
    assert fixes[0] is None and fixes[1] is not None and fixes[2] is not None
    assert fixes[1].time == pytest.approx(1798761600.0) and fixes[2].time == pytest.approx(
        1798761600.2
    )
