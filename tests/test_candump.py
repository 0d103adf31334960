"""The CAN log readers against hostile stamps and IDs: each bad line costs one counted record.

Real parsing end to end: candump text written to a file, read back, and where
the cost shows only in the engine's counters, replayed through the Engine.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from canspoofd.core.decode import FrameDecoder, encode_speed_and_steering, load_dbc
from canspoofd.core.engine import Engine
from canspoofd.model.events import Summary
from canspoofd.offline.replay import replay
from canspoofd.sources.logs import (
    CAN_LOOKAHEAD_LINES,
    MAX_UNCONFIRMED_JUMP_S,
    BadLine,
    FrameRecord,
    read_can_log,
    read_candump,
)

START = 1767225600.0  # 2026-01-01T00:00:00Z


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def _steady(
    n: int, start: float = START, period_s: float = 0.01, frame: str = "123#1122"
) -> list[str]:
    return [f"({start + i * period_s:.6f}) vcan0 {frame}" for i in range(n)]


def _drive_lines(demo_profile, n: int, start: float = START) -> list[str]:
    """A demo-car drive at 10 m/s, straight: speed and steering frames alternating at 100 Hz."""
    db = load_dbc(demo_profile.dbc_path)
    speed_id, speed = encode_speed_and_steering(db, demo_profile, speed_mps=10.0)
    steer_id, steer = encode_speed_and_steering(db, demo_profile, steering_wheel_rad=0.0)
    lines = []
    for i in range(n):
        frame_id, data = (speed_id, speed) if i % 2 == 0 else (steer_id, steer)
        lines.append(f"({start + i * 0.01:.6f}) vcan0 {frame_id:03X}#{data.hex().upper()}")
    return lines


def _replay(demo_profile, log: Path, tmp_path: Path) -> tuple[Engine, Summary]:
    nmea = tmp_path / "none.nmea"
    nmea.write_text("")
    engine = Engine(profile=demo_profile, decoder=FrameDecoder(demo_profile))
    events = list(replay(engine, log, nmea))
    summary = events[-1]
    assert isinstance(summary, Summary)
    return engine, summary


def test_one_absurd_future_stamp_costs_one_line(tmp_path):
    lines = _steady(10)
    lines[4] = "(99999999999.000000) vcan0 123#1122"
    lines[7] = f"({'9' * 400}.0) vcan0 123#1122"  # float() reads it as inf
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert len(records) == 10
    bad = [r for r in records if isinstance(r, BadLine)]
    assert [(b.line_no, b.reason) for b in bad] == [(5, "time_jump"), (8, "time_invalid")]
    # Each bad line is ordered after the last honoured frame, never at its own stamp.
    assert [b.time for b in bad] == [pytest.approx(START + 0.03), pytest.approx(START + 0.06)]
    good = [r for r in records if isinstance(r, FrameRecord)]
    assert [round(r.time - START, 2) for r in good] == [
        0.0,
        0.01,
        0.02,
        0.03,
        0.05,
        0.06,
        0.08,
        0.09,
    ]


def test_an_absurd_stamp_in_a_drive_does_not_switch_the_drive_off(demo_profile, tmp_path):
    """One stamp a century ahead costs one line, not every frame after it (nor an infinite end)."""
    lines = _drive_lines(demo_profile, 600)
    lines.insert(200, "(99999999999.0) vcan0 1F4#0000000000000000")
    lines.insert(400, f"({'1' * 400}) vcan0 1F4#0000000000000000")
    engine, summary = _replay(demo_profile, _write(tmp_path / "drive.log", lines), tmp_path)
    assert engine.counts["can_time_jump"] == 1 and engine.counts["can_time_invalid"] == 1
    assert engine.counts["can_time_backwards"] == 0
    assert engine.counts["speed_samples"] + engine.counts["steering_samples"] == 600
    assert summary.time == pytest.approx(START + 5.99)


def test_a_stamp_far_in_the_past_costs_one_backwards_frame(demo_profile, tmp_path):
    lines = _drive_lines(demo_profile, 300)
    lines.insert(150, "(1.000000) vcan0 1F4#0000000000000000")
    records = list(read_candump(_write(tmp_path / "drive.log", lines)))
    assert all(
        isinstance(r, FrameRecord) for r in records
    )  # the reader passes it; the engine judges
    engine, summary = _replay(demo_profile, tmp_path / "drive.log", tmp_path)
    assert engine.counts["can_time_backwards"] == 1 and summary.counts["bad_inputs"] == 1
    assert summary.time == pytest.approx(START + 2.99)


def test_a_confirmed_jump_is_honoured(tmp_path):
    """A logger restarted after five minutes: the next frame agrees, so the gap is real."""
    lines = _steady(3) + _steady(3, start=START + 300.0)
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert all(isinstance(r, FrameRecord) for r in records)
    assert [round(r.time - START, 2) for r in records] == [0.0, 0.01, 0.02, 300.0, 300.01, 300.02]


def test_a_slow_bus_is_a_run_of_confirmed_jumps(tmp_path):
    """Ignition off, one network-management frame every few seconds: each step is past the bound,
    and real.

    Only the last frame has no next one to confirm it, so it costs one line (a forged last stamp
    would otherwise be the summary's time).
    """
    lines = _steady(5, period_s=2 * MAX_UNCONFIRMED_JUMP_S + 1.0)
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert all(isinstance(r, FrameRecord) for r in records[:4]) and len(records) == 5
    assert isinstance(records[4], BadLine) and records[4].reason == "time_jump"


def test_a_jump_is_judged_by_the_next_frame_not_the_next_line(tmp_path):
    lines = [
        *_steady(2),
        "garbage",
        f"({START + 100:.6f}) vcan0 123#11",
        "more garbage",
        *_steady(2, START + 0.02),
    ]
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert [(r.line_no, r.reason) for r in records if isinstance(r, BadLine)] == [
        (3, "malformed_line"),
        (4, "time_jump"),
        (5, "malformed_line"),
    ]
    assert [r.line_no for r in records if isinstance(r, BadLine)] == [3, 4, 5]  # file order kept


def test_a_jump_waits_behind_a_bounded_number_of_bad_lines(tmp_path):
    """A jump followed by endless garbage is decided after CAN_LOOKAHEAD_LINES lines, not held."""
    garbage = ["garbage"] * (CAN_LOOKAHEAD_LINES + 10)
    lines = [
        *_steady(2),
        f"({START + 100:.6f}) vcan0 123#11",
        *garbage,
        *_steady(2, START + 100.01),
    ]
    records = iter(read_candump(_write(tmp_path / "x.log", lines)))
    first = [
        next(records) for _ in range(3 + CAN_LOOKAHEAD_LINES)
    ]  # decided before the frames after it
    assert isinstance(first[2], BadLine) and first[2].reason == "time_jump"
    assert all(r.time == pytest.approx(START + 0.01) for r in first[3:])
    rest = list(records)
    assert len(rest) == 12 and all(isinstance(r, FrameRecord) for r in rest[-2:])


def test_an_absurd_first_or_last_stamp_costs_one_line(tmp_path):
    lines = [
        "(99999999999.000000) vcan0 123#1122",
        *_steady(3),
        "(99999999999.000000) vcan0 123#1122",
    ]
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert (
        isinstance(records[0], BadLine)
        and records[0].reason == "time_jump"
        and records[0].time is None
    )
    assert isinstance(records[-1], BadLine) and records[-1].reason == "time_jump"
    assert records[-1].time == pytest.approx(START + 0.02)
    assert [r.frame_id for r in records if isinstance(r, FrameRecord)] == [0x123] * 3


def test_a_lone_frame_is_its_own_clock(tmp_path):
    records = list(read_candump(_write(tmp_path / "x.log", ["(5.000000) vcan0 123#11"])))
    assert records == [FrameRecord(5.0, 0x123, b"\x11")]


def test_negative_stamps_are_invalid_and_zero_is_a_relative_log(tmp_path):
    lines = ["(0.000000) vcan0 123#11", "(-5.000000) vcan0 123#11", "(0.010000) vcan0 123#11"]
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    assert (
        isinstance(records[1], BadLine)
        and records[1].reason == "time_invalid"
        and records[1].time == 0.0
    )
    assert [r.time for r in records if isinstance(r, FrameRecord)] == [0.0, 0.01]


def test_the_id_width_says_standard_or_extended(tmp_path):
    lines = [
        "(1.000000) vcan0 1F4#00",
        "(1.010000) vcan0 000001F4#00",
        "(1.020000) vcan0 18DAF110#00",
        "(1.030000) vcan0 20000004#0010000000000000",  # an error frame: its ID is the error class
        "(1.040000) vcan0 800#00",  # three digits, but more than 11 bits: candump never writes it
        "(1.050000) vcan0 1F4F#00",  # neither width
        "(1.060000) vcan0 C00001F4#00",
    ]  # EFF/RTR flag bits are not part of a logged ID
    records = list(read_candump(_write(tmp_path / "x.log", lines)))
    frames = [r for r in records if isinstance(r, FrameRecord)]
    assert [(r.frame_id, r.is_extended, r.is_error_frame) for r in frames] == [
        (0x1F4, False, False),
        (0x1F4, True, False),
        (0x18DAF110, True, False),
        (0x4, False, True),
    ]
    assert [(r.line_no, r.reason) for r in records if isinstance(r, BadLine)] == [
        (5, "malformed_line"),
        (6, "malformed_line"),
        (7, "malformed_line"),
    ]


def test_an_extended_id_is_not_the_standard_message(demo_profile, tmp_path):
    """000001F4 is a 29-bit ID: not VEHICLE_SPEED (0x1F4, 11-bit), whatever its bytes say."""
    lines = [line.replace(" 1F4#", " 000001F4#") for line in _drive_lines(demo_profile, 200)]
    engine, _ = _replay(demo_profile, _write(tmp_path / "drive.log", lines), tmp_path)
    assert engine.counts["speed_samples"] == 0 and engine.counts["steering_samples"] == 100
    assert engine.counts["can_unknown_id"] == 100


def test_python_can_logs_say_standard_or_extended_and_get_the_same_time_checks(tmp_path):
    path = tmp_path / "x.csv"
    with can.CSVWriter(str(path)) as writer:
        for i, (stamp, extended) in enumerate(
            [
                (10.0, False),
                (10.01, True),
                (99999999999.0, False),
                (10.02, False),
                (math.inf, False),
                (10.03, False),
            ]
        ):
            writer.on_message_received(
                can.Message(
                    timestamp=stamp, arbitration_id=0x1F4, is_extended_id=extended, data=bytes([i])
                )
            )
    records = list(read_can_log(path))
    assert [(r.reason, r.line_no) for r in records if isinstance(r, BadLine)] == [
        ("time_jump", 3),
        ("time_invalid", 5),
    ]
    frames = [r for r in records if isinstance(r, FrameRecord)]
    assert [(r.time, r.is_extended, r.data) for r in frames] == [
        (10.0, False, b"\0"),
        (10.01, True, b"\1"),
        (10.02, False, b"\3"),
        (10.03, False, b"\5"),
    ]


def test_a_can_fd_frame_in_a_python_can_log_is_malformed_as_in_candump(tmp_path):
    """A 64-byte FD frame on the speed ID is not the classic speed message, in either reader."""
    path = tmp_path / "x.asc"
    with can.ASCWriter(str(path)) as writer:
        writer.on_message_received(
            can.Message(
                timestamp=1.0,
                arbitration_id=0x1F4,
                is_extended_id=False,
                is_fd=True,
                data=bytes(64),
            )
        )
        writer.on_message_received(
            can.Message(timestamp=1.01, arbitration_id=0x1F4, is_extended_id=False, data=bytes(8))
        )
    records = list(read_can_log(path))
    assert (
        isinstance(records[0], BadLine)
        and records[0].reason == "malformed_line"
        and records[0].line_no == 1
    )
    assert (
        isinstance(records[1], FrameRecord)
        and records[1].data == bytes(8)
        and not records[1].is_extended
    )
    candump = list(
        read_candump(_write(tmp_path / "x.log", ["(1.000000) vcan0 1F4##0" + "00" * 64]))
    )
    assert isinstance(candump[0], BadLine) and candump[0].reason == "malformed_line"


def test_malformed_lines_are_counted_as_lines_not_frames(demo_profile, tmp_path):
    good = _drive_lines(demo_profile, 200)
    malformed = ["garbage", "(1767225600.5) vcan0 12X#11", "(1767225600.6) vcan0 124#112", "#"]
    lines = good[:50] + malformed[:2] + good[50:120] + malformed[2:] + good[120:]
    lines.insert(0, "a line before any frame")
    engine, summary = _replay(demo_profile, _write(tmp_path / "drive.log", lines), tmp_path)
    assert summary.counts["frames"] == len(good)
    assert summary.counts["can_malformed_line"] == len(malformed) + 1
    assert summary.counts["bad_inputs"] == len(malformed) + 1
    # A frame whose stamp is refused is still a frame, rejected: one of each, and the books balance.
    jumped = _write(
        tmp_path / "jump.log", [*good[:100], "(99999999999.0) vcan0 1F4#00", *good[100:]]
    )
    engine, summary = _replay(demo_profile, jumped, tmp_path)
    assert summary.counts["frames"] == len(good) + 1 and summary.counts["can_time_jump"] == 1
    assert not any(engine.unaccounted().values())
