"""sim.can_traffic and offline.candump: receive times, the engine model, and the candump writer."""

from __future__ import annotations

import io
import math

import can
import numpy as np
import pytest
from can.io import CanutilsLogWriter

from canspoofd.core.decode import FrameDecoder, load_dbc
from canspoofd.model.samples import SpeedSample
from canspoofd.offline.candump import CanFrame, candump_line, write_candump
from canspoofd.sim.can_traffic import (
    CAN_JITTER_MAX_S,
    SPEED_PERIOD_S,
    can_frames,
    engine_rpm,
    stamps,
)
from canspoofd.sim.driver import STEP_S, Truth
from canspoofd.sources.logs import FrameRecord, read_candump

START_US = 1_767_225_600_000_000


def test_stamps_are_periodic_with_bounded_jitter():
    times = stamps(np.random.default_rng(1), 10.0, 0.02)
    assert len(times) == pytest.approx(500, abs=1)
    assert times.min() >= 0.0 and times.max() < 10.0
    steps = np.diff(times)
    assert np.abs(steps - 0.02).max() <= 2 * CAN_JITTER_MAX_S + 1e-12
    assert steps.mean() == pytest.approx(0.02, rel=1e-3)


def test_engine_rpm_is_the_gear_ratio_over_the_tyre_and_idles_at_720():
    # 10 m/s is third gear (ratio 5.6): v / r * ratio, in revolutions per minute.
    assert float(engine_rpm(np.array([10.0]))[0]) == pytest.approx(
        10.0 / 0.32 * 5.6 * 60.0 / (2 * math.pi)
    )
    assert engine_rpm(np.array([0.0, 0.5])).tolist() == [720.0, 720.0]


def _constant_truth(speed_mps: float, wheel_rad: float, duration_s: float) -> Truth:
    t = np.arange(0.0, duration_s + STEP_S / 2, STEP_S)
    ones = np.ones_like(t)
    return Truth(
        t, speed_mps * t, 0 * t, 0 * t, speed_mps * ones, wheel_rad * ones, speed_mps * t, 0 * t
    )


def test_frames_carry_the_truth_through_the_profile(demo_profile):
    truth = _constant_truth(12.0, math.radians(-30.0), 5.0)
    db = load_dbc(demo_profile.dbc_path, strict=demo_profile.dbc_strict)
    frames = can_frames(
        truth,
        demo_profile,
        db,
        np.random.default_rng(2),
        duration_s=5.0,
        start_us=START_US,
        speed_scale_error=0.05,
        sensor_noise_scale=0.0,
    )
    assert frames == sorted(frames, key=lambda f: (f.time_us, f.frame_id))
    assert frames[0].time_us >= START_US and frames[-1].time_us < START_US + 5_000_000
    decoder = FrameDecoder(demo_profile)
    speed_id = db.get_message_by_name(demo_profile.speed.message).frame_id
    speeds = [
        decoder.decode(f.frame_id, f.data, f.time_us / 1e6)
        for f in frames
        if f.frame_id == speed_id
    ]
    assert len(speeds) == pytest.approx(5.0 / SPEED_PERIOD_S, abs=1)
    # No sensor noise: 12 m/s read 5 % high, to the DBC's 0.01 km/h.
    assert all(isinstance(s, SpeedSample) for s in speeds)
    assert {round(s.speed_mps * 3.6, 2) for s in speeds} == {round(12.0 * 1.05 * 3.6, 2)}


def test_candump_line_is_candump_minus_l():
    assert candump_line(CanFrame(START_US + 4530, 0x1F4, bytes(8)), "vcan0") == (
        "(1767225600.004530) vcan0 1F4#0000000000000000"
    )
    assert candump_line(CanFrame(START_US, 0x18DAF110, b"\x01\xab"), "can1") == (
        "(1767225600.000000) can1 18DAF110#01AB"
    )
    assert candump_line(CanFrame(0, 0x7FF, b""), "vcan0") == "(0.000000) vcan0 7FF#"


def test_candump_line_is_python_cans_line_without_the_direction_flag():
    frames = [
        CanFrame(START_US + 4530, 0x1F4, bytes.fromhex("0000010000000000")),
        CanFrame(START_US + 999_999, 0x186, b"\x01"),
        CanFrame(START_US + 1_000_000, 0x18DAF110, b"\xff" * 8),
    ]
    buffer = io.StringIO()
    writer = CanutilsLogWriter(buffer, channel="vcan0")
    for f in frames:
        writer.on_message_received(
            can.Message(
                timestamp=f.time_us / 1e6,
                arbitration_id=f.frame_id,
                data=f.data,
                is_extended_id=f.frame_id > 0x7FF,
            )
        )
    theirs = buffer.getvalue().splitlines()
    assert [line.removesuffix(" R") for line in theirs] == [
        candump_line(f, "vcan0") for f in frames
    ]
    assert all(line.endswith(" R") for line in theirs)


def test_written_log_reads_back_frame_for_frame(tmp_path):
    frames = [
        CanFrame(START_US + 20_000 * k, 0x1F4 if k % 2 else 0x18DAF110, bytes([k, 255 - k]))
        for k in range(50)
    ]
    path = tmp_path / "x.log"
    write_candump(path, frames, "vcan0")
    records = list(read_candump(path))
    assert all(isinstance(r, FrameRecord) for r in records)
    assert [(round(r.time * 1e6), r.frame_id, r.data, r.is_extended) for r in records] == [
        (f.time_us, f.frame_id, f.data, f.frame_id > 0x7FF) for f in frames
    ]
