"""`canspoofd replay` on inputs a newcomer gets wrong: garbage for GPS, garbage for CAN.

In process, through the real command line, readers and engine; stderr is what the user reads.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from canspoofd.cli import main
from canspoofd.commands.replay import NOTHING_TESTED
from canspoofd.log import DETAIL_CHARS, printable
from conftest import FIXTURES, PROFILES

# Ten seconds of the clean urban drive: enough frames and fixes, quick to replay.
LINES = 2000


@pytest.fixture
def drive(tmp_path: Path) -> tuple[Path, Path]:
    can = tmp_path / "drive.log"
    with (FIXTURES / "clean_urban.log").open() as handle:
        can.write_text("".join(next(handle) for _ in range(LINES)))
    nmea = tmp_path / "drive.nmea"
    nmea.write_text((FIXTURES / "clean_urban.nmea").read_text())
    return can, nmea


def _garbage(path: Path, size: int = 20_000) -> Path:
    path.write_bytes(random.Random(20).randbytes(size))
    return path


def _replay(can: Path, nmea: Path, events: Path, *extra: str) -> int:
    return main(
        [
            "replay",
            "--can",
            str(can),
            "--gps",
            str(nmea),
            "--profile",
            str(PROFILES / "demo.toml"),
            "--events",
            str(events),
            *extra,
        ]
    )


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_random_bytes_for_gps_are_one_clear_warning_and_a_failure(drive, tmp_path, capsys):
    can, _ = drive
    gps = _garbage(tmp_path / "random.nmea")
    status = _replay(can, gps, tmp_path / "events.jsonl")
    err = capsys.readouterr().err
    assert status == NOTHING_TESTED
    verdicts = [line for line in err.splitlines() if "no GPS fix" in line]
    assert len(verdicts) == 1
    assert f"no GPS fix in {gps}: " in verdicts[0]
    assert "none a valid RMC/GGA with a fix" in verdicts[0] and "right baud" in verdicts[0]
    # Every line the user reads is plain ASCII, and no rejected input is shown whole.
    assert err.isascii()
    rejected = [line for line in err.splitlines() if "input_rejected" in line]
    assert rejected and all(len(line) < 300 for line in rejected)
    events = _events(tmp_path / "events.jsonl")
    first_frame_s = float(can.read_text().split(")", 1)[0][1:])
    assert events[0]["event"] == "started" and events[0]["time"] == pytest.approx(first_frame_s)
    assert events[-1]["counts"].get("fixes", 0) == 0


def test_random_bytes_for_can_say_so(drive, tmp_path, capsys):
    _, nmea = drive
    can = _garbage(tmp_path / "random.log")
    status = _replay(can, nmea, tmp_path / "events.jsonl", "--quiet")
    err = capsys.readouterr().err
    assert status == NOTHING_TESTED
    assert f"no speed or steering sample from {can}: 0 frames (" in err
    assert "malformed_line" in err and "candump -L" in err
    # The drive starts at the first fix: garbage lines carry no time of their own.
    events = _events(tmp_path / "events.jsonl")
    assert events[0]["event"] == "started" and events[0]["time"] > 1.7e9


def test_a_good_drive_passes_without_a_verdict(drive, tmp_path, capsys):
    can, nmea = drive
    assert _replay(can, nmea, tmp_path / "events.jsonl") == 0
    assert "no GPS fix" not in capsys.readouterr().err


def test_a_gps_file_with_nothing_in_it(drive, tmp_path, capsys):
    can, _ = drive
    empty = tmp_path / "empty.nmea"
    empty.write_text("")
    assert _replay(can, empty, tmp_path / "events.jsonl", "--quiet") == NOTHING_TESTED
    assert f"no GPS fix in {empty}: it holds no lines" in capsys.readouterr().err


def test_printable_escapes_and_caps():
    assert printable("$GPRMC\x11\ufffd\\") == "$GPRMC\\x11\\ufffd\\"
    long = printable("\x00" * 1000)
    assert long.isascii() and len(long) == DETAIL_CHARS + 3 and long.endswith("...")
    assert printable("a" * DETAIL_CHARS) == "a" * DETAIL_CHARS
