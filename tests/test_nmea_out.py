"""--nmea-out: the trusted NMEA stream, the sink alone (pty and FIFO) and in the live daemon.

The daemon test drives the demo car straight north (virtual CAN bus, a pty as
the GPS port, as in test_daemon_live), then jumps the GPS 100 m east with
consecutive=1: the output switches from the receiver's own sentences to
dead-reckoned ones (RMC mode E) on the true track, and no
jumped position ever appears on it.
"""

from __future__ import annotations

import asyncio
import json
import os
import select
import stat
import time
import uuid

import can
import pytest
from structlog.testing import capture_logs

from canspoofd.core.nmea import NmeaParser, format_fix
from canspoofd.errors import SourceError
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.events import Position
from canspoofd.model.geo import LocalFrame
from canspoofd.sinks.nmea_out import NmeaOut
from conftest import wait_for
from test_daemon_live import LAT0, LON0, SPEED_MPS, Pty, StraightDrive, fast_profile

T0 = 1_765_000_000.0
FRAME = LocalFrame(LAT0, LON0)  # built once: a frame is slow to set up


def open_reader(path) -> int:
    return os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)


def read_lines(fd: int, count: int, timeout_s: float = 2.0) -> list[str]:
    """Read until `count` complete lines have arrived (or fail after timeout_s)."""
    data = b""
    deadline = time.monotonic() + timeout_s
    while data.count(b"\n") < count:
        left = deadline - time.monotonic()
        assert left > 0, f"timed out: {data!r}"
        if select.select([fd], [], [], left)[0]:
            data += os.read(fd, 65536)
    return data.decode().splitlines()


def read_available(fd: int) -> bytes:
    data = b""
    while select.select([fd], [], [], 0.05)[0]:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        data += chunk
    return data


def fix_lines(n: int, *, east_m: float = 0.0) -> list[str]:
    lat, lon = FRAME.to_latlon(east_m, SPEED_MPS * 0.1 * n)
    return format_fix(T0 + 0.1 * n, lat, lon, speed_mps=SPEED_MPS, course_deg=0.0)


def reconstructed(n: int) -> Position:
    lat, lon = FRAME.to_latlon(0.0, SPEED_MPS * 0.1 * n)
    return Position(
        time=T0 + 0.1 * n,
        lat=lat,
        lon=lon,
        source="reconstructed",
        speed_mps=SPEED_MPS,
        course_deg=0.0,
    )


def check_estimated(lines: list[str], position: Position) -> None:
    """One RMC (no GGA: gpsd reads its 0 satellites as no fix) with a good checksum, mode E, at
    the position's lat/lon."""
    assert [line[3:6] for line in lines] == ["RMC"]
    parser = NmeaParser()
    fix = parser.feed(lines[0])
    assert not parser.rejected
    assert fix is not None and abs(fix.time - position.time) < 0.011
    assert fix.lat_deg == pytest.approx(position.lat, abs=1e-6)
    assert fix.lon_deg == pytest.approx(position.lon, abs=1e-6)
    assert lines[0].split("*")[0].split(",")[12] == "E"


# -- the sink alone: pty --------------------------------------------------------------------


def test_pty_passes_through_while_trusted_and_synthesises_otherwise(tmp_path):
    path = tmp_path / "run" / "nmea"
    sink = NmeaOut(path)
    sink.open()
    try:
        assert path.is_symlink() and os.readlink(path).startswith("/dev/pts/")
        assert stat.S_ISCHR(os.stat(path).st_mode)
        reader = open_reader(path)
        try:
            sent = [*fix_lines(0), "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39"]
            for line in sent:
                sink.forward(line)
            sink.publish(reconstructed(0))  # trusted: nothing synthesised
            assert read_lines(reader, 3) == sent  # byte-identical, CRLF-terminated
            assert read_available(reader) == b""

            sink.trusted = False
            sink.forward(fix_lines(1, east_m=100.0)[0])  # untrusted: never passed on
            sink.publish(
                Position(time=T0, lat=LAT0, lon=LON0, source="gps")
            )  # only reconstructions
            position = reconstructed(2)
            sink.publish(position)
            out = read_lines(reader, 1)
            check_estimated(out, position)
            assert read_available(reader) == b""
            assert (sink.forwarded, sink.synthesised, sink.written, sink.dropped) == (3, 1, 4, 0)
        finally:
            os.close(reader)
    finally:
        sink.close()
    assert not path.exists() and not path.is_symlink()  # our symlink is removed


def test_pty_without_reader_drops_old_lines_and_never_blocks(tmp_path):
    path = tmp_path / "nmea"
    sink = NmeaOut(path, max_backlog=1024)
    sink.open()
    try:
        epochs = [fix_lines(n) for n in range(3000)]
        started = time.monotonic()
        for lines in epochs:
            for line in lines:
                sink.forward(line)
        assert time.monotonic() - started < 2.0
        assert sink.dropped > 5000  # what the kernel took is counted in written, and again if stale
        # Then at a receiver's pace (the kernel moves each write to the slave side between two;
        # in a burst its count of unread bytes lags): a reader that comes late gets the latest
        # sentences, not a stale queue.
        for n in range(3000, 3100):
            for line in fix_lines(n):
                sink.forward(line)
            time.sleep(0.002)
        reader = open_reader(path)
        try:
            # gpsd writes to the device while probing it: that must not get in the way.
            writer = os.open(path, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
            os.write(writer, b"$PUBX,00*33\r\n" * 100)
            os.close(writer)
            backlog = read_available(reader)
            assert (
                0 < len(backlog) <= 1024 + 200
            )  # max_backlog and the epoch written after the check
            assert (
                backlog.endswith(b"\r\n")
                and backlog.decode().splitlines()[-1] == fix_lines(3099)[-1]
            )
            for line in fix_lines(3100):
                sink.forward(line)
            assert read_lines(reader, 2) == fix_lines(3100)
        finally:
            os.close(reader)
    finally:
        sink.close()


def test_stale_pty_symlink_is_replaced_other_files_are_refused(tmp_path):
    path = tmp_path / "nmea"
    path.symlink_to("/dev/pts/99999")  # left by a run that was killed
    sink = NmeaOut(path)
    sink.open()
    assert os.readlink(path) == sink.device != "/dev/pts/99999"
    sink.close()
    assert not path.is_symlink()

    path.write_text("not a device\n")
    with pytest.raises(SourceError, match="neither a FIFO nor a symlink to a pty"):
        NmeaOut(path).open()
    assert path.read_text() == "not a device\n"


def test_drops_are_logged_at_powers_of_ten(tmp_path):
    path = tmp_path / "fifo"
    os.mkfifo(path)
    sink = NmeaOut(path)
    with capture_logs() as logs:
        sink.open()
        for n in range(150):  # one line at a time, nobody reading
            sink.forward(fix_lines(n)[0])
    dropped = [entry["dropped"] for entry in logs if entry["event"] == "nmea_out_dropped"]
    assert dropped == [1, 2, 3, 10, 100] and sink.dropped == 150
    sink.close()


# -- the sink alone: FIFO -------------------------------------------------------------------


def test_fifo_without_reader_then_with_one_then_full_then_gone(tmp_path):
    path = tmp_path / "nmea.fifo"
    os.mkfifo(path)
    sink = NmeaOut(path, max_backlog=1024)
    sink.open()
    try:
        assert sink.kind == "fifo"
        started = time.monotonic()
        for n in range(100):  # nobody reading: dropped at once
            sink.forward(fix_lines(n)[0])
        assert sink.dropped == 100 and sink.written == 0

        reader = open_reader(path)
        sink.forward(fix_lines(100)[0])
        sink.trusted = False
        sink.publish(reconstructed(101))
        out = read_lines(reader, 2)
        assert out[0] == fix_lines(100)[0]
        check_estimated(out[1:], reconstructed(101))
        sink.trusted = True

        # The reader stops reading: the unread backlog stays small, the rest is dropped.
        dropped = sink.dropped
        for n in range(2000):
            sink.forward(fix_lines(n)[0])
        assert sink.dropped - dropped > 1500
        assert len(read_available(reader)) <= 1024 + 100

        os.close(reader)  # the reader goes away: EPIPE, counted, the FIFO re-opened later
        sink.forward(fix_lines(1)[0])
        assert sink._fifo is None
        reader = open_reader(path)
        sink.forward(fix_lines(2)[0])
        assert read_lines(reader, 1) == [fix_lines(2)[0]]
        os.close(reader)
        assert time.monotonic() - started < 3.0  # nothing ever waited for the reader
    finally:
        sink.close()
    assert stat.S_ISFIFO(os.lstat(path).st_mode)  # someone else's FIFO: left in place


# -- in the live daemon ---------------------------------------------------------------------


@pytest.mark.parametrize("consecutive", [1, 3])
def test_daemon_switches_to_dead_reckoning_on_a_gps_jump(tmp_path, consecutive):
    """consecutive=3: the first jumped epochs are only suspect (the engine has not latched), and
    are already withheld: what goes out for them is the reconstruction."""
    profile = fast_profile()
    channel = f"nmea-out-{uuid.uuid4().hex[:8]}"
    gps = Pty()
    out_path = tmp_path / "run" / "nmea"
    events_path = tmp_path / "events.jsonl"
    config = DaemonConfig(
        profile=profile,
        iface=channel,
        gps=gps.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        events_path=events_path,
        consecutive=consecutive,
        nmea_out=out_path,
        status_period_s=0.2,
    )
    frame = FRAME
    sent: dict[str, bool] = {}  # every line the receiver sent -> jumped?
    received = bytearray()

    async def main():
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        await wait_for(
            lambda: run.done() or (daemon.nmea_out is not None and daemon.nmea_out.kind == "pty"),
            10,
            "the NMEA output",
        )
        assert not run.done(), run
        reader = open_reader(out_path)
        loop = asyncio.get_running_loop()
        loop.add_reader(reader, lambda: received.extend(os.read(reader, 65536)))
        sender = can.Bus(channel=channel, interface="virtual")
        car = StraightDrive(
            sender,
            profile,
            gps.write,
            on_lines=lambda lines, jumped: sent.update((line, jumped) for line in lines),
        )

        def estimated() -> int:
            return sum(
                1 for line in bytes(received).decode().splitlines() if line.endswith(",E*", 0, -2)
            )

        driver = asyncio.create_task(car.run())
        try:
            await wait_for(lambda: daemon.engine.counts["fixes_tested"] >= 5, 10, "tested fixes")
            await wait_for(
                lambda: received.count(b"\n") >= 10, 5, "pass-through on the NMEA output"
            )
            assert estimated() == 0
            car.jump_m = 100.0
            await wait_for(
                lambda: daemon.engine.counts["spoofing_detected"] == 1, 5, "spoofing detected"
            )
            await wait_for(lambda: estimated() >= 2, 5, "two dead-reckoned RMC on the NMEA output")
        finally:
            car.stop = True
            await driver
            stop.set()
            summary = await asyncio.wait_for(run, 10)
            loop.remove_reader(reader)
            os.close(reader)
            sender.shutdown()
        return car.start, summary

    try:
        start, summary = asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        gps.close()

    lines = bytes(received).decode().split("\r\n")
    assert lines[-1] == "" and all(lines[:-1])  # whole lines only
    lines = lines[:-1]
    first_e = next(
        i for i, line in enumerate(lines) if "RMC" in line and line.endswith(",E*", 0, -2)
    )
    passed, synthesised = lines[:first_e], lines[first_e:]
    assert len(passed) >= 10
    # Before the switch: the receiver's own sentences, unchanged, none of them jumped.
    assert all(line in sent and not sent[line] for line in passed)
    # After it: only dead-reckoned RMC, never the receiver's (jumped) sentences.
    assert not any(line in sent for line in synthesised)
    assert len(synthesised) >= 2
    parser = NmeaParser()
    for rmc in synthesised:
        assert rmc[3:6] == "RMC" and rmc.endswith(",E*", 0, -2)
        fix = parser.feed(rmc)
        assert fix is not None
        east_m, north_m = frame.to_xy(fix.lat_deg, fix.lon_deg)
        assert abs(east_m) < 10.0, "a dead-reckoned position off the true track"
        assert abs(north_m - SPEED_MPS * (fix.time - start)) < 10.0
    assert not parser.rejected
    # No position on the output is anywhere near the jumped track.
    parser = NmeaParser()
    for line in lines:
        fix = parser.feed(line)
        if fix is not None:
            assert abs(frame.to_xy(fix.lat_deg, fix.lon_deg)[0]) < 10.0
    assert (
        summary.counts["nmea_out_written"] == len(lines) and summary.counts["nmea_out_dropped"] == 0
    )
    # The engine made position events for the NMEA output; the JSON consumers did not ask for them.
    kinds = [json.loads(line)["event"] for line in events_path.read_text().splitlines()]
    assert "position" not in kinds and "spoofing_detected" in kinds
    assert not out_path.exists() and not out_path.is_symlink()


def test_daemon_refuses_an_nmea_out_that_is_not_a_fifo_or_pty(tmp_path):
    gps = Pty()
    bad = tmp_path / "nmea"
    bad.write_text("")
    config = DaemonConfig(
        profile=fast_profile(),
        iface=f"bad-{uuid.uuid4().hex[:8]}",
        gps=gps.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        nmea_out=bad,
    )
    try:
        with pytest.raises(SourceError, match="--nmea-out"):
            asyncio.run(
                asyncio.wait_for(Daemon(config, SdNotifier(None)).serve(asyncio.Event()), 10)
            )
    finally:
        gps.close()


def test_cli_option_reaches_the_config(tmp_path):
    import argparse

    from canspoofd.commands.live import add_arguments, config_from_args
    from test_daemon_live import DEMO

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--iface", "vcan0", "--gps", "/dev/null", "--profile", str(DEMO)]
    assert config_from_args(parser.parse_args(base)).nmea_out is None
    config = config_from_args(parser.parse_args([*base, "--nmea-out", str(tmp_path / "nmea")]))
    assert config.nmea_out == tmp_path / "nmea" and config.positions is False
