"""NMEA files as the replay reads them: dated, ordered, streamed, a hostile line costing one."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canspoofd.core.nmea import NmeaParser, format_fix, format_sentence
from canspoofd.sources.logs import MAX_UNCONFIRMED_NMEA_JUMP_S, read_nmea_file
from conftest import FIXTURES

MIDNIGHT = 1798761600.0  # 2027-01-01T00:00:00Z


def _drive(start: float, seconds: float, hz: float = 5.0) -> list[str]:
    lines: list[str] = []
    for n in range(int(seconds * hz)):
        lines += format_fix(start + n / hz, 42.3 + n * 1e-6, -83.2, speed_mps=10.0, course_deg=90.0)
    return lines


def _redate(line: str, date: str) -> str:
    """The same RMC with another ddmmyy, checksum recomputed: what a spoofer can send."""
    fields = line[1 : line.index("*")].split(",")
    fields[9] = date
    return format_sentence(",".join(fields))


def _times(path, lines: list[str]) -> list[float]:
    path.write_text("\n".join(lines) + "\n")
    return [r.time for r in read_nmea_file(path)]


def test_a_drive_across_midnight_is_stamped_continuously(tmp_path):
    lines = _drive(MIDNIGHT - 5.0, 10.0)
    times = _times(tmp_path / "m.nmea", lines)
    parser = NmeaParser()
    utc = [fix.utc_time for fix in map(parser.feed, lines) if fix is not None]
    assert times[::2] == pytest.approx(utc, abs=1e-6)  # each RMC's record time is its own UTC
    assert times[1::2] == times[::2]  # the GGA of an epoch shares it
    assert max(b - a for a, b in itertools.pairwise(times)) == pytest.approx(0.2)
    assert times[-1] == pytest.approx(MIDNIGHT + 4.8)


def test_gga_after_midnight_before_the_rmc_says_so_takes_the_next_day(tmp_path):
    rmc, gga = format_fix(MIDNIGHT - 0.2, 42.3, -83.2, speed_mps=10.0, course_deg=90.0)
    rmc2, gga2 = format_fix(MIDNIGHT, 42.3, -83.2, speed_mps=10.0, course_deg=90.0)
    times = _times(tmp_path / "g.nmea", [rmc, gga, gga2, rmc2])
    assert times == pytest.approx([MIDNIGHT - 0.2, MIDNIGHT - 0.2, MIDNIGHT, MIDNIGHT])


def test_the_reader_streams(tmp_path):
    path = tmp_path / "s.nmea"
    path.write_text("\n".join(_drive(MIDNIGHT, 2.0)) + "\n")
    records = read_nmea_file(path)
    assert isinstance(records, Iterator) and not isinstance(records, list)
    assert next(records).line.startswith("$GPRMC") and len(list(records)) == 19


@pytest.mark.parametrize(
    "hostile",
    [
        lambda line: _redate(line, "020127"),  # one RMC dated a day ahead
        lambda line: _redate(line, "311226"),  # or behind
        lambda line: format_sentence(
            "GPGGA,120000.00,4218.0,N,08312.0,W,1,09,0.9,0.0,M,0.0,M,,"
        ),  # noon
    ],
)
@pytest.mark.parametrize("at", [0, 20, 98])  # the first line, the middle, the last RMC
def test_one_absurd_line_keeps_the_running_time_and_costs_only_itself(tmp_path, hostile, at):
    lines = _drive(MIDNIGHT + 3600.0, 10.0)
    clean = _times(tmp_path / "clean.nmea", lines)
    lines[at] = hostile(lines[at])
    times = _times(tmp_path / "hostile.nmea", lines)
    assert times == sorted(times)  # a stream heapq.merge can take
    assert [t for n, t in enumerate(times) if n != at] == [
        t for n, t in enumerate(clean) if n != at
    ]
    neighbour = clean[at - 1] if at else clean[at]
    assert times[at] == pytest.approx(neighbour)
    assert [
        r.line for r in read_nmea_file(tmp_path / "hostile.nmea")
    ] == lines  # text passed on unchanged


def test_a_jump_the_next_lines_confirm_is_honoured(tmp_path):
    # A logger gap of a minute, and a receiver back a day later (a restart on another date).
    before = _drive(MIDNIGHT + 3600.0, 2.0)
    after_gap = _drive(MIDNIGHT + 3662.0, 2.0)
    next_day = _drive(MIDNIGHT + 3600.0 + 86400.0, 2.0)
    times = _times(tmp_path / "j.nmea", before + after_gap + next_day)
    assert times[len(before)] == pytest.approx(MIDNIGHT + 3662.0)
    assert times[len(before) + len(after_gap)] == pytest.approx(MIDNIGHT + 3600.0 + 86400.0)
    assert times == sorted(times)


def test_a_jump_under_the_bound_is_taken_as_it_is(tmp_path):
    lines = _drive(MIDNIGHT + 3600.0, 2.0)
    lines[4] = format_fix(
        MIDNIGHT + 3600.0 + MAX_UNCONFIRMED_NMEA_JUMP_S - 1.0,
        42.3,
        -83.2,
        speed_mps=10.0,
        course_deg=90.0,
    )[0]
    times = _times(tmp_path / "u.nmea", lines)
    assert times[4] == pytest.approx(MIDNIGHT + 3600.0 + MAX_UNCONFIRMED_NMEA_JUMP_S - 1.0)


def test_lines_without_a_time_take_the_line_before_and_zda_dates_gga(tmp_path):
    gga = format_fix(MIDNIGHT + 10.0, 42.3, -83.2, speed_mps=10.0, course_deg=90.0)[1]
    lines = [
        "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39",
        format_sentence("GPZDA,000010.00,01,01,2027,00,00"),
        gga,
        "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39",
    ]
    assert _times(tmp_path / "z.nmea", lines) == pytest.approx([MIDNIGHT + 10.0] * 4)


def test_a_leap_second_line_is_ordered_between_its_neighbours(tmp_path):
    body = "GPRMC,{},A,4217.5847,N,08313.8000,W,19.44,90.0,{},,,A"
    lines = [
        format_sentence(body.format(t, d))
        for t, d in [
            ("235959.80", "311216"),
            ("235960.00", "311216"),
            ("235960.80", "311216"),
            ("000000.00", "010117"),
        ]
    ]
    times = _times(tmp_path / "leap.nmea", lines)
    assert times == sorted(set(times)) and times[-1] == 1483228800.0


def test_one_rmc_a_day_ahead_costs_a_replay_one_fix_not_the_drive(tmp_path):
    from canspoofd.core.decode import FrameDecoder
    from canspoofd.core.engine import Engine
    from canspoofd.data import find_fixture
    from canspoofd.model.events import SpoofingDetected, Summary
    from canspoofd.model.profile import load_profile
    from canspoofd.offline.replay import replay

    fixture = find_fixture("attack_jump", FIXTURES)
    lines = fixture.nmea.read_text().splitlines()
    at = next(
        n for n, line in enumerate(lines) if n > 400 and line.startswith("$GPRMC")
    )  # before the attack
    lines[at] = _redate(lines[at], "020126")
    hostile = tmp_path / "hostile.nmea"
    hostile.write_text("\n".join(lines) + "\n")
    profile = load_profile(fixture.profile_path)
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        method="kinematic",
        detector_name="consistency",
    )
    events = list(replay(engine, fixture.can_log, hostile))
    summary = events[-1]
    assert isinstance(summary, Summary)
    counts = summary.counts
    rmc_lines = sum(line.startswith("$GPRMC") for line in lines)
    assert counts["gps_time_implausible"] == 1 and counts.get("gps_time_backwards", 0) == 0
    assert counts["fixes"] == rmc_lines - 1
    alarms = [e for e in events if isinstance(e, SpoofingDetected)]
    assert fixture.attack_start is not None
    assert alarms and 0.0 <= alarms[0].time - fixture.attack_start <= 3.0


_LINE_BREAKS = (
    "\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"  # what a text file or str.splitlines breaks at
)
_LINE = st.one_of(
    st.text(st.characters(exclude_categories=["Cs"], exclude_characters=_LINE_BREAKS), max_size=90),
    st.sampled_from(_drive(MIDNIGHT - 1.0, 2.0)),
    st.builds(
        _redate,
        st.sampled_from(_drive(MIDNIGHT, 1.0)[::2]),
        st.sampled_from(["010127", "020127", "311299", "000000", "321326", "nan", ""]),
    ),
)


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(lines=st.lists(_LINE, max_size=40))
def test_any_file_gives_one_finite_record_per_line_in_order(tmp_path, lines):
    path = tmp_path / "any.nmea"
    path.write_text("\n".join(lines) + "\n")
    records = list(read_nmea_file(path))
    assert [r.line for r in records] == [line.strip() for line in lines if line.strip()]
    assert all(math.isfinite(r.time) for r in records)
