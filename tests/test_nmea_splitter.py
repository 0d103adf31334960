"""The serial line splitter: NMEA sentences out of a port that also carries u-blox UBX packets."""

from __future__ import annotations

import asyncio
import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from canspoofd.core.nmea import format_fix
from canspoofd.sources.nmea_source import (
    MAX_LINE_BYTES,
    UBX_MAX_FRAME_BYTES,
    SerialNmeaSource,
    _LineSplitter,
)
from conftest import wait_for
from test_daemon_live import Pty


def ubx(msg_class: int, msg_id: int, payload: bytes) -> bytes:
    """A UBX frame: sync 0xB5 0x62, class, id, little-endian length, payload, 8-bit Fletcher
    checksum over class..payload (u-blox 8 protocol specification, section 32.4)."""
    body = bytes([msg_class, msg_id]) + len(payload).to_bytes(2, "little") + payload
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return b"\xb5\x62" + body + bytes([ck_a, ck_b])


SENTENCES = [
    line
    for n in range(5)
    for line in format_fix(1767225600.0 + n * 0.2, 42.3, -83.2, speed_mps=10.0, course_deg=90.0)
]
PACKETS = [
    ubx(0x01, 0x07, bytes(range(92))),  # NAV-PVT: its 92 bytes hold 0x0A ('\n') and 0x24 ('$')
    ubx(
        0x01, 0x35, b"\r\n$\x00\x01\r\n$$!" + bytes(range(200, 256)) + b"$"
    ),  # NAV-SAT: CR LF and starts
    ubx(
        0x02, 0x15, bytes(range(11, 36)) * 100
    ),  # RXM-RAWX, 2500 bytes without '\n': past MAX_LINE_BYTES
    ubx(0x05, 0x01, b"\x06\x01"),  # ACK-ACK
]
# Each packet follows a sentence's CR LF, as a receiver sends them: between sentences, not in one.
STREAM = b"".join(
    s.encode() + b"\r\n" + p for s, p in zip(SENTENCES, PACKETS * 2, strict=False)
) + b"".join(s.encode() + b"\r\n" for s in SENTENCES[len(PACKETS) * 2 :])
# The frames taken whole, in stream order; RXM-RAWX is over UBX_MAX_FRAME_BYTES, so noise.
FRAMES = [p for p in PACKETS * 2 if len(p) <= UBX_MAX_FRAME_BYTES]
NOISE_BYTES = 2 * len(PACKETS[2])


def test_the_packets_are_real_ubx():
    assert PACKETS[3] == b"\xb5\x62\x05\x01\x02\x00\x06\x01\x0f\x38"  # the ACK-ACK u-blox documents
    assert len(PACKETS[2]) > MAX_LINE_BYTES + UBX_MAX_FRAME_BYTES and b"\n" not in PACKETS[2]
    assert len(FRAMES) == 6


def test_every_sentence_survives_ubx_between_them_and_the_frames_are_taken_whole():
    splitter = _LineSplitter()
    assert splitter.feed(STREAM) == SENTENCES
    assert splitter.take_frames() == FRAMES and splitter.ubx_frames == len(FRAMES)
    assert splitter.noise_bytes == NOISE_BYTES and splitter.noise_lines > 0
    assert splitter.take_frames() == []


def test_a_frame_with_a_wrong_checksum_is_noise_and_the_sentence_after_it_survives():
    broken = bytearray(PACKETS[0])
    broken[-1] ^= 0xFF
    splitter = _LineSplitter()
    assert splitter.feed(bytes(broken) + SENTENCES[0].encode() + b"\r\n") == [SENTENCES[0]]
    assert splitter.take_frames() == [] and splitter.noise_bytes > 0


def test_a_forged_length_holds_the_sentences_back_no_longer_than_its_bound():
    # A sync and a length of 1016 bytes that never comes whole: the sentences behind it wait
    # until the frame's bound, then come out.
    forged = b"\xb5\x62\x01\x07" + (UBX_MAX_FRAME_BYTES - 8).to_bytes(2, "little")
    tail = b"".join(s.encode() + b"\r\n" for s in SENTENCES)
    assert len(forged) + len(tail) < UBX_MAX_FRAME_BYTES
    splitter = _LineSplitter()
    lines = splitter.feed(forged + tail)
    lines += splitter.feed(b"\x00" * (UBX_MAX_FRAME_BYTES - len(forged) - len(tail)))
    assert lines == SENTENCES and splitter.take_frames() == []


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=len(STREAM)), max_size=40))
def test_any_split_of_the_stream_gives_the_same_sentences(cuts):
    splitter = _LineSplitter()
    lines: list[str] = []
    edges = [0, *sorted(cuts), len(STREAM)]
    for start, end in itertools.pairwise(edges):
        lines += splitter.feed(STREAM[start:end])
    assert lines == SENTENCES and splitter.noise_bytes == NOISE_BYTES
    assert splitter.take_frames() == FRAMES


def test_a_line_without_a_sentence_is_noise_and_a_bad_sentence_is_passed_on():
    splitter = _LineSplitter()
    assert splitter.feed(b"\xff\xfe garbage at the wrong baud\r\n\r\n$GPRMC,junk*00\r\n") == [
        "$GPRMC,junk*00"
    ]
    assert (
        splitter.noise_bytes == len(b"\xff\xfe garbage at the wrong baud\r\n")
        and splitter.noise_lines == 1
    )


def test_text_inside_a_whole_frame_is_no_line():
    # UBX-INF carries ASCII: "$x,1" then LF inside a frame whose checksum holds.
    splitter = _LineSplitter()
    info = ubx(0x04, 0x02, b"$x,1\n")
    assert splitter.feed(info + SENTENCES[0].encode() + b"\r\n") == [SENTENCES[0]]
    assert splitter.take_frames() == [info] and splitter.noise_bytes == 0


def test_the_serial_source_recovers_every_sentence_from_a_pty():
    pty = Pty()
    got: list[str] = []

    async def main() -> SerialNmeaSource:
        source = SerialNmeaSource(pty.name, 9600, lambda line, _: got.append(line))
        source.open()  # raw mode from here on: the pty passes the bytes through unchanged
        task = asyncio.create_task(source.run())
        try:
            for n in range(0, len(STREAM), 97):
                pty.write_bytes(STREAM[n : n + 97])
                await asyncio.sleep(0)
            await wait_for(lambda: len(got) >= len(SENTENCES), 5, "every sentence")
        finally:
            task.cancel()
            await source.close()
        return source

    try:
        source = asyncio.run(main())
    finally:
        pty.close()
    assert got == SENTENCES
    assert source._splitter.noise_bytes == NOISE_BYTES
