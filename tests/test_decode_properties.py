"""Properties of the CAN input boundary on arbitrary input (hypothesis).

The candump reader never raises and gives one record per non-empty line, each
frame with a finite stamp and an ID and payload a CAN frame can have; one
absurd stamp costs exactly its own line. The decoder raises nothing but
FrameRejected and returns only finite samples, for the shipped profiles and
for a DBC with float signals.
"""

from __future__ import annotations

import math
import struct
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canspoofd.core.decode import FrameDecoder
from canspoofd.errors import FrameRejected
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import SpeedSample
from canspoofd.sources.logs import (
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    MAX_UNCONFIRMED_JUMP_S,
    BadLine,
    FrameRecord,
    read_candump,
)
from conftest import PROFILES
from test_decode import write_float_profile

CAN_REASONS = {"malformed_line", "time_invalid", "time_jump"}
# No deadline: a loaded machine writes files slowly, and speed is for benchmarks.
PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Stamps as a logger, a fuzzer or a broken clock would write them.
_stamps = st.one_of(
    st.floats(min_value=0, max_value=2e9).map(lambda t: f"{t:.6f}"),
    st.integers(min_value=-(10**6), max_value=10**12).map(str),
    st.integers(min_value=1, max_value=500).map(lambda n: "9" * n + ".0"),
    st.text("0123456789.-e", max_size=12),
)
_ids = st.one_of(
    st.integers(0, 0xFFF).map(lambda i: f"{i:03X}"),
    st.integers(0, 0xFFFFFFFF).map(lambda i: f"{i:08X}"),
    st.text("0123456789abcdefABCDEFX", max_size=10),
)
_payloads = st.one_of(
    st.binary(max_size=10).map(lambda b: b.hex().upper()),
    st.sampled_from(["R", "R8", "#00"]),
    st.text("0123456789ABCDEFR#", max_size=20),
)
_candump_lines = st.builds(
    "({}) {} {}#{}{}".format,
    _stamps,
    st.sampled_from(["vcan0", "can0", ""]),
    _ids,
    _payloads,
    st.sampled_from(["", " R", " T", " X"]),
)
# Anything a text file can hold on one line (no line breaks, nothing UTF-8 cannot write).
_any_line = st.text(
    st.characters(exclude_categories=["Cs"], exclude_characters="\r\n"), max_size=60
)
_lines = st.lists(st.one_of(_candump_lines, _any_line), max_size=25)


def _read(lines: list[str]) -> list[FrameRecord | BadLine]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.log"
        path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
        return list(read_candump(path))


@PROPERTY
@given(_lines)
def test_read_candump_gives_one_sound_record_per_line(lines):
    records = _read(lines)
    assert len(records) == sum(1 for line in lines if line.strip())
    bad_lines = [r.line_no for r in records if isinstance(r, BadLine)]
    assert bad_lines == sorted(bad_lines)
    for record in records:
        if isinstance(record, BadLine):
            assert record.source == "can" and record.reason in CAN_REASONS
            assert record.time is None or (math.isfinite(record.time) and record.time >= 0)
            continue
        assert math.isfinite(record.time) and record.time >= 0
        assert (
            0
            <= record.frame_id
            <= (CAN_EFF_MASK if record.is_extended or record.is_error_frame else CAN_SFF_MASK)
        )
        assert not (record.is_extended and record.is_error_frame)
        assert isinstance(record.data, bytes) and len(record.data) <= 8


@PROPERTY
@given(
    steps=st.lists(
        st.floats(min_value=0.0, max_value=0.9 * MAX_UNCONFIRMED_JUMP_S), min_size=1, max_size=30
    ),
    where=st.integers(min_value=0),
    ahead_s=st.floats(min_value=MAX_UNCONFIRMED_JUMP_S * 4, max_value=1e12),
)
def test_one_absurd_stamp_costs_exactly_its_line(steps, where, ahead_s):
    """A steady log with one line stamped far ahead reads as the log without it, that line a
    time_jump."""
    times = [1767225600.0]
    for step in steps:
        times.append(times[-1] + step)
    lines = [f"({t:.6f}) can0 123#11" for t in times]
    where %= len(lines) + 1
    forged = [*lines[:where], f"({times[-1] + ahead_s:.6f}) can0 123#22", *lines[where:]]
    clean, attacked = _read(lines), _read(forged)
    frames = [r for r in attacked if isinstance(r, FrameRecord)]
    bad = [r for r in attacked if isinstance(r, BadLine)]
    assert frames == clean
    assert [(b.line_no, b.reason) for b in bad] == [(where + 1, "time_jump")]


@pytest.fixture(scope="module")
def decoders(tmp_path_factory):
    shipped = [
        FrameDecoder(load_profile(PROFILES / name))
        for name in ("demo.toml", "toyota_rav4_2018.toml")
    ]
    return [*shipped, FrameDecoder(write_float_profile(tmp_path_factory.mktemp("float")))]


@PROPERTY
@given(
    data=st.data(),
    time=st.one_of(
        st.floats(min_value=0, max_value=2e9),
        st.floats(),
        st.sampled_from([math.nan, math.inf, -math.inf]),
    ),
)
def test_decode_raises_only_frame_rejected_and_returns_finite_samples(decoders, data, time):
    decoder = data.draw(st.sampled_from(decoders))
    # Mostly the profile's own messages in their own format, so that most draws reach the signals.
    own = [(int(f["can_id"]), bool(f["extended"])) for f in decoder.can_filters()]
    frame_id, is_extended = data.draw(
        st.one_of(
            st.sampled_from(own),
            st.sampled_from(own).map(lambda m: (m[0], not m[1])),
            st.tuples(st.integers(-1, 2**32), st.booleans()),
        )
    )
    # Raw bytes, and bytes that are IEEE singles or a double: float signals meet NaN and inf.
    payload = data.draw(
        st.one_of(
            st.binary(min_size=8, max_size=8),
            st.binary(max_size=16),
            st.tuples(st.floats(width=32), st.floats(width=32)).map(
                lambda f: struct.pack("<ff", *f)
            ),
            st.floats().map(lambda f: struct.pack("<d", f)),
        )
    )
    try:
        sample = decoder.decode(frame_id, payload, time, is_extended=is_extended)
    except FrameRejected as exc:
        assert exc.reason in {"unknown_id", "wrong_dlc", "undecodable", "time_invalid"}
        return
    assert (
        frame_id,
        is_extended,
    ) in own  # a sample only from the profile's messages, in their format
    assert math.isfinite(sample.time) and sample.time == time
    value = sample.speed_mps if isinstance(sample, SpeedSample) else sample.steering_wheel_rad
    assert math.isfinite(value)


@PROPERTY
@given(data=st.data(), speed=st.floats(width=32), fine=st.floats(width=32), angle=st.floats())
def test_float_signals_decode_to_finite_samples_or_undecodable(decoders, data, speed, fine, angle):
    """The float car's own messages carrying any IEEE value: a finite sample, or 'undecodable'."""
    decoder = decoders[-1]
    message_id, payload = data.draw(
        st.sampled_from([(500, struct.pack("<ff", speed, fine)), (0x19A, struct.pack("<d", angle))])
    )
    try:
        sample = decoder.decode(message_id, payload, 1.0, is_extended=message_id == 0x19A)
    except FrameRejected as exc:
        assert exc.reason == "undecodable"
        return
    value = sample.speed_mps if isinstance(sample, SpeedSample) else sample.steering_wheel_rad
    assert math.isfinite(value)
