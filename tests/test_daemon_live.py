"""The live daemon, in-process: a python-can virtual bus, a pty as the GPS port, the alert socket.

The drive is built from dbc/demo.toml: a straight run north at 10 m/s,
CAN speed + steering at 50 Hz, RMC + GGA at 10 Hz, then the GPS jumps 100 m
east. Along the way the GPS port is unplugged and re-plugged (the path is a
symlink swapped to a new pty), the CAN bus fails and comes back after two
failed re-opens, and malformed NMEA, a short frame and an error frame are
fed in. Everything waits on conditions with timeouts; the drive itself is
real time (the engine's time is the receive time), about 4 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from canspoofd.core.decode import encode_speed_and_steering, load_dbc
from canspoofd.core.nmea import format_fix
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.geo import LocalFrame
from canspoofd.model.profile import load_profile
from canspoofd.sources.can_bus import Backoff
from conftest import wait_for

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "dbc" / "demo.toml"
CANSPOOFD = Path(sys.executable).with_name("canspoofd")
LAT0, LON0 = 48.1374, 11.5755
SPEED_MPS = 10.0
SCHEMA = {"time", "gps", "reconstructed", "distance_m", "method", "detector"}


def fast_profile():
    profile = load_profile(DEMO)
    # Align on a short, recent window so a few seconds of driving are enough.
    rec = dataclasses.replace(
        profile.reconstruction, anchor_lag_s=0.5, align_window_s=1.5, min_align_travel_m=5.0
    )
    return dataclasses.replace(profile, reconstruction=rec)


class NotifySocket:
    """The test's stand-in for systemd's $NOTIFY_SOCKET."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.messages: list[str] = []

    def poll(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages

    def seen(self, field: str) -> bool:
        return any(field in m.split("\n") for m in self.poll())

    def close(self) -> None:
        self.sock.close()


class Client:
    """An alert-socket client collecting the JSON-lines stream."""

    def __init__(self) -> None:
        self.events: list[dict] = []
        self.task: asyncio.Task | None = None

    async def connect(self, path: Path) -> Client:
        reader, self.writer = await asyncio.open_unix_connection(str(path))

        async def collect() -> None:
            while line := await reader.readline():
                self.events.append(json.loads(line))

        self.task = asyncio.create_task(collect())
        return self

    def kinds(self) -> list[str]:
        return [e["event"] for e in self.events]

    def has(self, kind: str) -> bool:
        return kind in self.kinds()


class Pty:
    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        os.set_blocking(self.master, False)  # the test must never hang on a full pty
        self.name = os.ttyname(self.slave)

    def write(self, text: str) -> None:
        # The daemon may be between ports: a real receiver's bytes would be lost too.
        with contextlib.suppress(OSError):
            os.write(self.master, text.encode())

    def write_bytes(self, data: bytes) -> None:
        """All of ``data``, or an error: for tests that must know every byte was sent."""
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def point_link(link: Path, target: str) -> None:
    tmp = link.with_name(link.name + ".new")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    os.replace(tmp, link)  # atomic: the daemon sees the old device or the new one


class StraightDrive:
    """A car driving north at SPEED_MPS on a virtual bus: speed and steering at 50 Hz, and RMC+GGA
    at 10 Hz handed to ``write_gps``. Setting ``jump_m`` moves the GPS that far east."""

    def __init__(
        self, sender: can.BusABC, profile, write_gps, *, on_lines=lambda lines, jumped: None
    ) -> None:
        db = load_dbc(profile.dbc_path)
        self._frames = [
            encode_speed_and_steering(db, profile, speed_mps=SPEED_MPS),
            encode_speed_and_steering(db, profile, steering_wheel_rad=0.0),
        ]
        self._sender, self._write_gps, self._on_lines = sender, write_gps, on_lines
        self._frame = LocalFrame(LAT0, LON0)
        self.start = time.time()  # when the car passed (LAT0, LON0)
        self.jump_m = 0.0
        self.stop = False

    async def run(self) -> None:
        tick = 0
        while not self.stop:
            now = time.time()
            for frame_id, data in self._frames:
                self._sender.send(
                    can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
                )
            if tick % 5 == 0:
                lat, lon = self._frame.to_latlon(self.jump_m, SPEED_MPS * (now - self.start))
                lines = format_fix(now, lat, lon, speed_mps=SPEED_MPS, course_deg=0.0)
                self._on_lines(lines, self.jump_m > 0)
                self._write_gps("".join(line + "\r\n" for line in lines))
            tick += 1
            await asyncio.sleep(0.02)

    async def drive_until_alarm(self, daemon, *, fixes: int = 20) -> None:
        """Drive (in a task of its own) until ``daemon`` took ``fixes`` fixes, jump GPS 100 m
        east, and stop once its alarm is out."""
        driving = asyncio.create_task(self.run())
        try:
            await wait_for(lambda: daemon.engine.counts["fixes"] >= fixes, 15, f"{fixes} fixes")
            self.jump_m = 100.0
            await wait_for(lambda: daemon.engine.counts["alerts"] >= 1, 15, "the alarm")
        finally:
            self.stop = True
            await driving


def test_live_drive_detects_jump_and_survives_faults(tmp_path):
    profile = fast_profile()
    db = load_dbc(profile.dbc_path)
    channel = f"canspoofd-test-{uuid.uuid4().hex[:8]}"
    link = tmp_path / "gps"
    alerts = tmp_path / "run" / "alerts.sock"
    notify = NotifySocket(tmp_path / "notify.sock")
    ptys = [Pty()]
    point_link(link, ptys[0].name)

    # The daemon's bus factory: python-can virtual, but the test can make re-opens fail.
    fail_next: list[BaseException] = []
    buses: list[can.BusABC] = []

    def factory() -> can.BusABC:
        if fail_next:
            raise fail_next.pop(0)
        bus = can.Bus(channel=channel, interface="virtual", can_filters=filters)
        buses.append(bus)
        return bus

    from canspoofd.core.decode import FrameDecoder

    filters = FrameDecoder(profile).can_filters()
    speed_id, _ = encode_speed_and_steering(db, profile, speed_mps=SPEED_MPS)

    config = DaemonConfig(
        profile=profile,
        iface=channel,
        gps=str(link),
        can_interface="virtual",
        alert_socket=alerts,
        events_path=tmp_path / "events.jsonl",
        consecutive=1,
        positions=True,
        can_backoff=Backoff(0.05, 0.2),
        gps_backoff=Backoff(0.05, 0.2),
        status_period_s=0.2,
        watchdog_input_s=1.0,
        can_bus_factory=factory,
    )
    notifier = SdNotifier(str(notify.path), watchdog_usec=200_000)

    async def main():
        daemon = Daemon(config, notifier)
        stop = asyncio.Event()

        async def drain_notify():  # as systemd would: the kernel queues only 10 datagrams
            while True:
                notify.poll()
                await asyncio.sleep(0.01)

        poller = asyncio.create_task(drain_notify())
        run = asyncio.create_task(daemon.serve(stop))
        await wait_for(lambda: notify.seen("READY=1") or run.done(), 10, "READY=1")
        assert not run.done(), run
        first, second = await Client().connect(alerts), await Client().connect(alerts)
        # A client that connects and never reads: it must not hold anyone up.
        stuck = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        stuck.connect(str(alerts))
        await wait_for(lambda: daemon.alerts.clients == 3, 5, "three clients")

        sender = can.Bus(channel=channel, interface="virtual")
        state = {"pty": ptys[0]}
        car = StraightDrive(sender, profile, lambda text: state["pty"].write(text))
        driver = asyncio.create_task(car.run())
        try:
            await wait_for(lambda: daemon.engine.counts["fixes"] >= 5, 10, "first fixes")
            # Bad input: none of it may stop the daemon; all of it is counted.
            state["pty"].write("$GPRMC,this,is,not,nmea*00\r\n$GPGGA,garbage\r\n")
            sender.send(can.Message(arbitration_id=speed_id, data=b"\x01", is_extended_id=False))
            sender.send(
                can.Message(
                    arbitration_id=speed_id,
                    is_error_frame=True,
                    is_extended_id=False,
                    data=b"\x00" * 8,
                )
            )
            await wait_for(
                lambda: (
                    daemon.engine.counts["can_wrong_dlc"] >= 1
                    and daemon.engine.counts["can_error_frame"] >= 1
                ),
                5,
                "bad frames counted",
            )

            # Unplug the GPS and plug in "another" one at the same path.
            ptys.append(Pty())
            point_link(link, ptys[1].name)
            ptys[0].close()
            state["pty"] = ptys[1]
            await wait_for(lambda: daemon.gps.reconnects == 1, 5, "GPS reconnect")
            fixes = daemon.engine.counts["fixes"]
            await wait_for(
                lambda: daemon.engine.counts["fixes"] >= fixes + 5, 5, "fixes from the new port"
            )

            # The CAN interface goes away, the first two re-opens fail, then it is back.
            fail_next.extend([OSError(errno.ENODEV, "No such device")] * 2)
            buses[0].shutdown()
            await wait_for(lambda: daemon.can.reconnects == 1, 5, "CAN reconnect")
            frames = daemon.engine.counts["frames"]
            await wait_for(
                lambda: daemon.engine.counts["frames"] >= frames + 20, 5, "frames on the new bus"
            )

            # Enough trusted driving for the reconstruction to be aligned, then the spoof.
            await wait_for(lambda: daemon.engine.counts["fixes_tested"] >= 5, 10, "tested fixes")
            assert not first.has("spoofing_detected")
            car.jump_m = 100.0
            await wait_for(
                lambda: first.has("spoofing_detected") and second.has("spoofing_detected"),
                5,
                "spoofing_detected on both clients",
            )
            assert notify.seen("WATCHDOG=1")
        finally:
            car.stop = True
            await driver
            stop.set()
            summary = await asyncio.wait_for(run, 10)
            poller.cancel()
            sender.shutdown()
        await wait_for(
            lambda: first.has("summary") and second.has("summary"), 5, "summary on the socket"
        )
        stuck.close()
        return daemon, summary, first, second

    try:
        _, summary, first, second = asyncio.run(asyncio.wait_for(main(), 45))
    finally:
        for p in ptys:
            p.close()
    notify.poll()
    notify.close()

    kinds = first.kinds()
    assert kinds[0] == "started" and first.events[0]["mode"] == "live"
    detected = next(e for e in first.events if e["event"] == "spoofing_detected")
    assert detected.keys() >= SCHEMA
    assert set(detected["gps"]) == {"lat", "lon"} and set(detected["reconstructed"]) == {
        "lat",
        "lon",
    }
    assert 80.0 < detected["distance_m"] < 120.0
    assert (
        detected["method"] == "kinematic" and detected["detector"] == "consistency"
    )  # the default
    assert detected["test"] == "position" and detected["statistic"] > detected["gate"] > 0
    assert kinds.count("spoofing_detected") == 1
    assert kinds[-1] == "summary"
    # Both clients saw the same stream (the second connected just after the first).
    assert second.kinds() == kinds

    counts = summary.counts
    assert counts["spoofing_detected"] == 1
    assert counts.get("nmea_bad_checksum", 0) + counts.get("nmea_parse_error", 0) >= 2
    assert counts["can_wrong_dlc"] >= 1 and counts["can_error_frame"] >= 1
    assert counts["bad_inputs"] >= 3
    assert counts["gps_reconnects"] == 1 and counts["can_reconnects"] == 1
    assert first.events[-1]["counts"] == json.loads(summary.to_json())["counts"]

    # The same stream went to --events as bare JSON lines.
    lines = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in lines] == kinds

    messages = notify.messages
    assert messages[0].startswith("READY=1")
    assert any(m.startswith("STATUS=") and "frames" in m for m in messages)
    assert "WATCHDOG=1" in messages
    assert messages[-1].startswith("STOPPING=1")
    assert not alerts.exists()  # the socket is removed on shutdown


def test_sigterm_stops_cleanly_with_summary(tmp_path):
    """In-process: SIGTERM to ourselves goes through the daemon's handler, not pytest's."""
    profile = fast_profile()
    pty = Pty()
    notify = NotifySocket(tmp_path / "notify.sock")
    config = DaemonConfig(
        profile=profile,
        iface=f"sig-{uuid.uuid4().hex[:8]}",
        gps=pty.name,
        can_interface="virtual",
        alert_socket=tmp_path / "a.sock",
        status_period_s=0.1,
    )
    previous = signal.getsignal(signal.SIGTERM)

    async def main():
        daemon = Daemon(config, SdNotifier(str(notify.path)))
        run = asyncio.create_task(daemon.serve(asyncio.Event(), handle_signals=True))
        await wait_for(lambda: notify.seen("READY=1") or run.done(), 10, "READY=1")
        client = await Client().connect(tmp_path / "a.sock")
        await wait_for(lambda: client.has("started"), 5, "started")
        pty.write("$GPRMC,junk*00\r\n")
        await wait_for(lambda: daemon.engine.counts["nmea_sentences"] >= 1, 5, "a sentence")
        os.kill(os.getpid(), signal.SIGTERM)
        summary = await asyncio.wait_for(run, 10)
        await wait_for(lambda: client.has("summary"), 5, "summary")
        return summary

    try:
        summary = asyncio.run(asyncio.wait_for(main(), 20))
    finally:
        pty.close()
    assert (
        summary.counts.get("nmea_bad_checksum", 0) + summary.counts.get("nmea_parse_error", 0) == 1
    )
    assert notify.seen("STOPPING=1")
    assert signal.getsignal(signal.SIGTERM) == previous  # handlers are put back
    notify.close()


def run_cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(CANSPOOFD), *args], capture_output=True, text=True, timeout=30, **kwargs
    )


@pytest.mark.parametrize(
    "args, expected",
    [
        (
            ["--iface", "nosuchcan0", "--gps", "/dev/null", "--profile", str(DEMO)],
            "nosuchcan0 does not exist",
        ),
        (
            [
                "--iface",
                "nosuchcan0",
                "--gps",
                "/dev/null",
                "--profile",
                "/nonexistent/profile.toml",
            ],
            "profile /nonexistent/profile.toml does not exist",
        ),
        (
            [
                "--iface",
                "x",
                "--gps",
                "/nonexistent/ttyUSB9",
                "--profile",
                str(DEMO),
                "--can-interface",
                "virtual",
                "--alert-socket",
                "none",
            ],
            "GPS port /nonexistent/ttyUSB9 does not exist",
        ),
        (
            [
                "--iface",
                "x",
                "--gps",
                "/dev/null",
                "--profile",
                str(DEMO),
                "--max-alert-clients",
                "0",
            ],
            "--max-alert-clients must be positive",
        ),
    ],
)
def test_startup_errors_are_one_line(args, expected):
    result = run_cli(*args)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], result.stderr


def test_process_sigterm_exit_zero(tmp_path):
    """The real entry point: READY over $NOTIFY_SOCKET, SIGHUP after a rotation of --events,
    SIGTERM, summary on stdout, status 0."""
    pty = Pty()
    notify = NotifySocket(tmp_path / "notify.sock")
    events = tmp_path / "events.jsonl"
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen(
        [
            str(CANSPOOFD),
            "--iface",
            "vcan-test",
            "--can-interface",
            "virtual",
            "--gps",
            pty.name,
            "--profile",
            str(DEMO),
            "--events",
            str(events),
            "--alert-socket",
            str(tmp_path / "alerts.sock"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 20
        while not notify.seen("READY=1"):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no READY=1"
            time.sleep(0.02)
        while not notify.seen("WATCHDOG=1"):  # fed during the start-up grace period
            assert time.monotonic() < deadline, "no WATCHDOG=1"
            time.sleep(0.02)
        events.rename(tmp_path / "events.jsonl.1")  # what logrotate does, then `systemctl reload`
        proc.send_signal(signal.SIGHUP)
        while not events.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no new events file after SIGHUP"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
        pty.close()
    assert proc.returncode == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    kinds = [r["event"] for r in records if r.get("logger") == "events"]
    assert kinds == ["started", "summary"]
    assert any(r["event"] == "signal_received" and r["signal"] == "SIGTERM" for r in records)
    assert any(r["event"] == "events_reopened" for r in records)
    assert [
        json.loads(x)["event"] for x in (tmp_path / "events.jsonl.1").read_text().splitlines()
    ] == ["started"]
    assert [json.loads(x)["event"] for x in events.read_text().splitlines()] == ["summary"]
    assert notify.seen("STOPPING=1")
    notify.close()


def test_watchdog_fed_only_while_can_flows(tmp_path):
    profile = fast_profile()
    db = load_dbc(profile.dbc_path)
    speed_id, speed_data = encode_speed_and_steering(db, profile, speed_mps=SPEED_MPS)
    channel = f"wd-{uuid.uuid4().hex[:8]}"
    pty = Pty()
    notify = NotifySocket(tmp_path / "notify.sock")
    config = DaemonConfig(
        profile=profile,
        iface=channel,
        gps=pty.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        watchdog_input_s=0.3,
    )

    def pings() -> int:
        return notify.poll().count("WATCHDOG=1")

    async def main():
        daemon = Daemon(config, SdNotifier(str(notify.path), watchdog_usec=100_000))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        sender = can.Bus(channel=channel, interface="virtual")
        try:
            await wait_for(lambda: notify.seen("READY=1") or run.done(), 10, "READY=1")
            await wait_for(lambda: pings() >= 1, 5, "a ping in the start-up grace period")
            # No frames: after watchdog_input_s the pings stop.
            await wait_for(lambda: not daemon._watchdog_fed, 5, "watchdog starved")
            starved_at = pings()
            await asyncio.sleep(0.3)
            assert pings() == starved_at
            # Frames again: pings resume.
            for _ in range(3):
                sender.send(
                    can.Message(arbitration_id=speed_id, data=speed_data, is_extended_id=False)
                )
            await wait_for(lambda: pings() > starved_at, 5, "pings resume")
        finally:
            stop.set()
            await asyncio.wait_for(run, 10)
            sender.shutdown()

    try:
        asyncio.run(asyncio.wait_for(main(), 20))
    finally:
        pty.close()
        notify.close()


def test_gps_file_is_fed_at_its_recorded_rate(tmp_path):
    from canspoofd.sources.nmea_source import NmeaFileSource, open_gps_source

    path = tmp_path / "drive.nmea"
    t0 = 1_700_000_000.0
    path.write_text(
        "".join(
            line + "\n"
            for n in range(6)
            for line in format_fix(t0 + 0.1 * n, LAT0, LON0, speed_mps=0.0, course_deg=0.0)
        )
    )
    got: list[tuple[str, float]] = []

    async def main():
        source = open_gps_source(str(path), 9600, lambda line, t: got.append((line, t)))
        assert isinstance(source, NmeaFileSource)
        await asyncio.wait_for(source.run(), 5)
        assert source.state == "finished"

    asyncio.run(main())
    assert len(got) == 12
    spread = got[-1][1] - got[0][1]
    assert 0.4 <= spread < 0.8  # five 0.1 s steps, stamped with the receive time
