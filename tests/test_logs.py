import pytest

from canspoofd.errors import SourceError
from canspoofd.sources.logs import BadLine, FrameRecord, read_can_log, read_nmea_file


def test_candump_reader_counts_malformed_lines(tmp_path):
    log = tmp_path / "x.log"
    log.write_text(
        "\n".join(
            [
                "(1.000000) vcan0 123#1122",
                "garbage line",
                "(1.100000) vcan0 12X#11",
                "(1.200000) vcan0 124#11223",  # odd number of nibbles
                "(1.300000) vcan0 125#R",
                "(1.400000) vcan0 20000080#0000000000000000",  # error frame
                "(1.500000) vcan0 18DAF110#0102",  # extended id
                "(1.600000) vcan0 126#00112233445566778899",  # more than 8 bytes
                "",
                "(1.700000) vcan0 127#AB T",
            ]
        )
        + "\n"
    )
    records = list(read_can_log(log))
    good = [r for r in records if isinstance(r, FrameRecord)]
    bad = [r for r in records if isinstance(r, BadLine)]
    assert [r.frame_id for r in good] == [0x123, 0x125, 0x80, 0x18DAF110, 0x127]
    assert good[0].data == b"\x11\x22" and good[1].data == b"" and good[2].is_error_frame
    assert [b.line_no for b in bad] == [2, 3, 4, 8]
    assert bad[0].time == 1.0  # ordered just after the last good frame


def test_missing_logs_say_so(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        read_can_log(tmp_path / "none.log")
    with pytest.raises(SourceError, match="does not exist"):
        read_nmea_file(tmp_path / "none.nmea")


def test_nmea_file_lines_take_the_rmc_date(tmp_path):
    path = tmp_path / "g.nmea"
    path.write_text(
        "\n".join(
            [
                "$GPGGA,235959.80,4217.5847,N,08313.8000,W,1,09,0.9,0.0,M,0.0,M,,*4F",
                "$GPRMC,235959.80,A,4217.5847,N,08313.8000,W,19.44,90.0,311226,,,A*7A",
                "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39",
                "$GPGGA,000000.00,4217.5847,N,08313.7900,W,1,09,0.9,0.0,M,0.0,M,,*4A",
            ]
        )
        + "\n"
    )
    times = [r.time for r in read_nmea_file(path)]
    end_of_2026 = 1798761600.0  # 2027-01-01T00:00:00Z
    assert times[0] == pytest.approx(end_of_2026 - 0.2) and times[1] == times[0] == times[2]
    assert times[3] == pytest.approx(end_of_2026)  # rolled over midnight before the next RMC


def test_nmea_lines_of_a_file_with_no_time_say_they_are_untimed(tmp_path):
    garbage = tmp_path / "g.nmea"
    garbage.write_bytes(
        b"\xff\xfe\x00$GPRMC,garbage\n\x1b[2J\n$GPGGA,120000.00,,,,,0,00,,,M,,M,,*00\n"
    )
    records = list(read_nmea_file(garbage))
    assert len(records) == 3 and not any(r.timed for r in records)
    assert {r.time for r in records} == {0.0}
    dated = tmp_path / "d.nmea"
    dated.write_text(
        "$GPRMC,235959.80,A,4217.5847,N,08313.8000,W,19.44,90.0,311226,,,A*7A\nnot nmea\n"
    )
    assert all(r.timed and r.time > 1.7e9 for r in read_nmea_file(dated))
