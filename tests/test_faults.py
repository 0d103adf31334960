"""The live daemon under faults and hostile input, in-process, on the bundled drives.

A drive from vcan_fixtures/ is played into a real daemon: its CAN frames on a
python-can virtual bus (stamped as the kernel would, with the wall clock at
reception), its NMEA through a real pty. The daemon's clock is the test's own
(``SteppingClock``): its monotonic time is the drive's time, so a 150 s drive
plays in a few seconds, and its wall clock can be stepped mid-drive as NTP or
a late RTC would. Each NMEA epoch (0.2 s) is played as one batch, and the test
waits until the daemon has taken all of it before the clock moves on, so every
stamp is the one a real-time run would have given.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import io
import json
import logging
import os
import re
import resource
import signal
import struct
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest
import structlog

from canspoofd.core.decode import FrameDecoder
from canspoofd.data import find_fixture
from canspoofd.errors import SourceError
from canspoofd.live.daemon import Daemon, DaemonConfig, route_library_logs
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.log import configure
from canspoofd.model.events import Event, GpsLost, Summary
from canspoofd.model.profile import load_profile
from canspoofd.sinks.alert_socket import AlertSocketServer
from canspoofd.sinks.jsonl_file import JsonLinesFile
from canspoofd.sources.logs import FrameRecord, read_can_log, read_nmea_file
from conftest import wait_for
from test_daemon_live import Pty

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "dbc" / "demo.toml"
BOOT_S = 1000.0  # the monotonic clock at the drive's start: any value, it only has to not step


class SteppingClock:
    """The daemon's clock in these tests: monotonic() follows the drive, wall() adds the steps."""

    def __init__(self, start_s: float) -> None:
        self._start_s = start_s
        self.drive_s = start_s  # the drive's time now (UNIX seconds, as recorded)
        self.wall_step_s = 0.0  # how far the system clock has been stepped since start

    def monotonic(self) -> float:
        return BOOT_S + self.drive_s - self._start_s

    def wall(self) -> float:
        return self.drive_s + self.wall_step_s


@dataclass
class Collector:
    events: list[Event] = field(default_factory=list)

    def publish(self, event: Event) -> None:
        self.events.append(event)

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]


@dataclass(frozen=True, slots=True)
class Epoch:
    time_s: float
    frames: list[FrameRecord]
    lines: list[str]


def load_epochs(name: str, frame_ids: set[int], until_s: float | None = None) -> list[Epoch]:
    """The drive as NMEA epochs, each with the CAN frames (of ``frame_ids``) recorded up to it."""
    fixture = find_fixture(name)
    frames = [
        r
        for r in read_can_log(fixture.can_log)
        if isinstance(r, FrameRecord) and r.frame_id in frame_ids
    ]
    sentences = list(read_nmea_file(fixture.nmea))
    start_s = sentences[0].time
    epochs: list[Epoch] = []
    next_frame = 0
    for record in sentences:
        if until_s is not None and record.time - start_s > until_s:
            break
        if epochs and epochs[-1].time_s == record.time:
            epochs[-1].lines.append(record.line)
            continue
        upto = next_frame
        while upto < len(frames) and frames[upto].time <= record.time:
            upto += 1
        epochs.append(Epoch(record.time, frames[next_frame:upto], [record.line]))
        next_frame = upto
    return epochs


# Called with the drive's seconds since start after each epoch's frames, before its lines; may
# return more frames to put on the bus (error frames), counted as sent.
OnEpoch = Callable[[float], "list[can.Message] | None"]


def as_received(lines: list[str]) -> bytes:
    """Sentences as a receiver sends them: each ended by CR LF."""
    return "".join(f"{line}\r\n" for line in lines).encode()


class FixturePlayer:
    """Plays epochs into a running daemon, one at a time, each taken whole before the clock
    moves."""

    def __init__(self, daemon: Daemon, clock: SteppingClock, sender: can.BusABC, pty: Pty) -> None:
        self.daemon, self.clock, self.sender, self.pty = daemon, clock, sender, pty
        self.frames_sent = 0
        self.sentences_sent = 0

    async def play(
        self,
        epochs: list[Epoch],
        *,
        on_epoch: OnEpoch = lambda _s: None,
        encode: Callable[[list[str]], bytes] | None = None,
        gps_taken: Callable[[Daemon], int] | None = None,
    ) -> None:
        """``gps_taken`` counts what the daemon has taken of the sentences sent (default: the
        engine's ``nmea_sentences``)."""
        encode = encode or as_received
        taken = gps_taken or (lambda d: d.engine.counts["nmea_sentences"])
        daemon, clock = self.daemon, self.clock
        start_s = epochs[0].time_s
        for epoch in epochs:
            clock.drive_s = epoch.time_s
            for frame in epoch.frames:
                # What the kernel would have stamped: the wall clock when the frame came in.
                self.sender.send(
                    can.Message(
                        arbitration_id=frame.frame_id,
                        data=frame.data,
                        is_extended_id=False,
                        timestamp=frame.time + clock.wall_step_s,
                    )
                )
            # A step now falls between the kernel's stamp of these frames and the daemon's read.
            extra = on_epoch(epoch.time_s - start_s) or []
            for message in extra:
                self.sender.send(message)
            self.pty.write_bytes(encode(epoch.lines))
            self.frames_sent += len(epoch.frames) + len(extra)
            self.sentences_sent += len(epoch.lines)
            assert daemon.can is not None
            frames, sentences = self.frames_sent, self.sentences_sent
            deadline = time.monotonic() + 5.0
            # Polled every millisecond, not wait_for's 10: there are 750 epochs to a drive.
            while daemon.can.frames < frames or taken(daemon) < sentences:
                assert time.monotonic() < deadline, (
                    f"epoch at {epoch.time_s - start_s:.1f} s not taken"
                )
                await asyncio.sleep(0.001)


def fixture_config(tmp_path: Path, clock: SteppingClock, **overrides) -> DaemonConfig:
    settings = {
        "profile": load_profile(DEMO),
        "iface": f"faults-{uuid.uuid4().hex[:8]}",
        "gps": str(tmp_path / "gps"),
        "can_interface": "virtual",
        "alert_socket": None,
        "log_events": False,
        "clock": clock,
    }
    settings.update(overrides)
    return DaemonConfig(**settings)  # type: ignore[arg-type]


async def start_daemon(
    config: DaemonConfig,
) -> tuple[Daemon, asyncio.Event, asyncio.Task[Summary], Collector]:
    daemon = Daemon(config, SdNotifier(None))
    stop = asyncio.Event()
    run = asyncio.create_task(daemon.serve(stop))
    await wait_for(
        lambda: (daemon.gps is not None and daemon.can is not None) or run.done(), 10, "daemon open"
    )
    assert not run.done(), run
    collector = Collector()
    daemon.sinks.append(collector)
    return daemon, stop, run, collector


def demo_frame_ids() -> set[int]:
    """The IDs the daemon's bus filters let through: only these are worth sending."""
    return {int(f["can_id"]) for f in FrameDecoder(load_profile(DEMO)).can_filters()}


# -- 1. the system clock steps mid-drive ----------------------------------------------------------

WALL_STEPS_S = {20.0: +1.0, 35.0: +2.5, 50.0: +5.0, 65.0: -0.5, 80.0: -2.0, 95.0: -5.0}


def test_wall_clock_steps_raise_no_alarm_and_drop_nothing(tmp_path):
    """NTP steps of +1, +2.5, +5, -0.5, -2 and -5 s during a clean drive: no alarm, no bad input."""
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("clean_urban", demo_frame_ids(), until_s=110.0)
    clock = SteppingClock(epochs[0].time_s)
    config = fixture_config(tmp_path, clock)
    steps = dict(WALL_STEPS_S)

    def step(drive_s: float) -> None:
        for at_s in [t for t in steps if t <= drive_s]:
            clock.wall_step_s += steps.pop(at_s)
        return None

    async def main() -> Summary:
        daemon, stop, run, _ = await start_daemon(config)
        sender = can.Bus(channel=config.iface, interface="virtual", preserve_timestamps=True)
        try:
            await FixturePlayer(daemon, clock, sender, pty).play(epochs, on_epoch=step)
        finally:
            stop.set()
            sender.shutdown()
        return await asyncio.wait_for(run, 10)

    try:
        summary = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        pty.close()
    counts = summary.counts
    assert not steps, "every step was applied"
    assert counts.get("alerts", 0) == 0 and counts.get("spoofing_detected", 0) == 0, counts
    assert counts["bad_inputs"] == 0, counts
    assert counts["fixes_tested"] > 450, counts
    # The steps fell between the kernel's stamps and the daemon's reads, and were seen there.
    assert counts["can_stamps_clamped"] > 0, counts


# -- 3. more alert clients than descriptors ------------------------------------------------------

# Run as a separate process: its sockets must not count against the daemon's descriptor limit.
IDLE_CLIENTS = """
import resource, socket, sys
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
sys.stdin.readline()  # go
held = []
for _ in range(int(sys.argv[2])):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(sys.argv[1])  # blocking: a full backlog waits (a non-blocking one gets EAGAIN)
    held.append(s)
print(len(held), flush=True)
sys.stdin.readline()  # done
"""


@contextlib.contextmanager
def descriptor_limit(soft: int):
    before = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, before[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, before)


def lowest_free_descriptor() -> int:
    """The number the next open would take. RLIMIT_NOFILE bounds descriptor numbers, not their
    count: a limit at the count of open ones still lets an open fill a hole below it."""
    free = os.dup(0)
    os.close(free)
    return free


def json_log(stream: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in stream.getvalue().splitlines() if line.startswith("{")]


def test_more_alert_clients_than_descriptors_still_detects(tmp_path):
    """A low RLIMIT_NOFILE and more idle clients than it allows: the attack is still detected, the
    state file still saved, and the refusals are a few counted JSON lines, not a flood."""
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("attack_jump", demo_frame_ids(), until_s=62.0)
    clock = SteppingClock(epochs[0].time_s)
    config = fixture_config(
        tmp_path,
        clock,
        alert_socket=tmp_path / "alerts.sock",
        events_path=tmp_path / "events.jsonl",
        state_dir=tmp_path / "state",
    )
    logs = io.StringIO()
    configure(json=True, stream=logs)

    async def main() -> tuple[Summary, int, Daemon]:
        warm_up = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            IDLE_CLIENTS,
            str(config.alert_socket),
            "0",
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
        )
        await warm_up.wait()  # the subprocess machinery's own descriptors, opened before the limit
        open_now = len(os.listdir("/proc/self/fd"))
        limit = open_now + 40
        with descriptor_limit(limit):
            daemon, stop, run, collector = await start_daemon(config)
            cap = daemon.alerts.max_clients  # type: ignore[union-attr]
            assert 0 < cap < 40
            clients = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                IDLE_CLIENTS,
                str(config.alert_socket),
                str(limit + 60),
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
            )
            assert clients.stdin is not None and clients.stdout is not None
            clients.stdin.write(b"go\n")
            connected = int(await asyncio.wait_for(clients.stdout.readline(), 20))
            sender = can.Bus(channel=config.iface, interface="virtual", preserve_timestamps=True)
            try:
                await FixturePlayer(daemon, clock, sender, pty).play(epochs)
                await wait_for(
                    lambda: "spoofing_detected" in collector.kinds(), 5, "the jump detected"
                )
            finally:
                stop.set()
                sender.shutdown()
                summary = await asyncio.wait_for(run, 10)
                clients.stdin.write(b"done\n")
                await clients.wait()
        return summary, connected, daemon

    try:
        summary, connected, daemon = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        structlog.reset_defaults()
        pty.close()
    counts = summary.counts
    cap = daemon.alerts.max_clients  # type: ignore[union-attr]
    assert counts["spoofing_detected"] == 1
    assert connected > 40 + cap
    assert (
        counts["alert_clients_refused"] == connected - cap and counts["alert_accept_failed"] == 0
    ), counts
    records = json_log(logs)
    budget = [r for r in records if r["event"] == "descriptor_budget"]
    assert budget and budget[0]["max_alert_clients"] == cap and budget[0]["level"] == "warning"
    refusals = [r for r in records if r["event"] == "alert_client_refused"]
    assert 3 <= len(refusals) <= 6 and refusals[-1]["refused"] <= counts["alert_clients_refused"]
    assert not [r for r in records if "resource" in str(r.get("message", ""))]
    assert (tmp_path / "state" / "learned_calibration.json").exists()
    assert not [r for r in records if r["event"] in ("calibration_save_failed", "sink_failed")]


def test_an_accept_without_descriptors_is_counted_and_retried(tmp_path):
    """No descriptor left for the accept itself: counted, logged once, retried a second later."""
    path = tmp_path / "alerts.sock"
    logs = io.StringIO()
    configure(json=True, stream=logs)

    async def main() -> AlertSocketServer:
        server = AlertSocketServer(path)
        await server.start()
        client = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            IDLE_CLIENTS,
            str(path),
            "1",
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
        )
        assert client.stdin is not None and client.stdout is not None
        try:
            with descriptor_limit(lowest_free_descriptor()):  # not one to spare
                client.stdin.write(b"go\n")
                await wait_for(lambda: server.accept_failed >= 1, 10, "a failed accept")
            await wait_for(lambda: server.clients == 1, 5, "the retry")
            assert int(await asyncio.wait_for(client.stdout.readline(), 5)) == 1
        finally:
            client.stdin.write(b"done\n")
            await client.wait()
            await server.close()
        return server

    try:
        server = asyncio.run(asyncio.wait_for(main(), 30))
    finally:
        structlog.reset_defaults()
    failures = [r for r in json_log(logs) if r["event"] == "alert_accept_failed"]
    assert server.accept_failed == len(failures) == 1  # one failure, then one retry a second later
    assert failures[0]["error"] == os.strerror(errno.EMFILE) and failures[0]["level"] == "error"


def test_library_logs_are_counted_json_not_a_flood():
    """asyncio's (and any library's) stdlib logging comes out as structlog JSON, rate-limited per
    message."""
    logs = io.StringIO()
    configure(json=True, stream=logs)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        route_library_logs()
        route_library_logs()  # idempotent: one handler
        for n in range(10_000):
            logging.getLogger("asyncio").error(
                "socket.accept() out of system resource\nsocket: <fd=%d>",
                n,
                exc_info=OSError(24, "Too many open files"),
            )
        logging.getLogger("can.interfaces.socketcan").warning("bus error")
    finally:
        root.handlers[:], root.level = handlers, level
        structlog.reset_defaults()
    records = json_log(logs)
    flood = [r for r in records if r["library"] == "asyncio"]
    assert [r["count"] for r in flood] == [1, 2, 3, 10, 100, 1000, 10_000]
    assert flood[0]["level"] == "error" and "Too many open files" in flood[0]["error"]
    assert [r["library"] for r in records if r["library"] != "asyncio"] == [
        "can.interfaces.socketcan"
    ]


# -- 4. the events file is rotated ---------------------------------------------------------------


def test_sighup_reopens_the_events_file_after_a_rotation(tmp_path):
    """logrotate renames the file, then `systemctl kill -s HUP`: what follows goes to a new file."""
    pty = Pty()
    events = tmp_path / "events.jsonl"
    config = DaemonConfig(
        profile=load_profile(DEMO),
        iface=f"hup-{uuid.uuid4().hex[:8]}",
        gps=pty.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        events_path=events,
    )
    previous = signal.getsignal(signal.SIGHUP)

    async def main() -> None:
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop, handle_signals=True))
        await wait_for(
            lambda: (events.exists() and events.read_text()) or run.done(), 10, "started written"
        )
        events.rename(tmp_path / "events.jsonl.1")
        os.kill(os.getpid(), signal.SIGHUP)
        await wait_for(lambda: events.exists() or run.done(), 5, "a new events file")
        assert not run.done(), run
        stop.set()
        await asyncio.wait_for(run, 10)

    try:
        asyncio.run(asyncio.wait_for(main(), 20))
    finally:
        pty.close()
    assert [
        json.loads(x)["event"] for x in (tmp_path / "events.jsonl.1").read_text().splitlines()
    ] == ["started"]
    assert [json.loads(x)["event"] for x in events.read_text().splitlines()] == ["summary"]
    assert signal.getsignal(signal.SIGHUP) == previous  # put back, as SIGTERM's is


# -- 5. a full disk ------------------------------------------------------------------------------


def test_events_on_a_full_disk_are_counted_and_detection_goes_on(tmp_path):
    """/dev/full fails every write with ENOSPC: the jump is still detected, each lost event
    counted."""
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("attack_jump", demo_frame_ids(), until_s=62.0)
    clock = SteppingClock(epochs[0].time_s)
    config = fixture_config(tmp_path, clock, events_path=Path("/dev/full"))
    logs = io.StringIO()
    configure(json=True, stream=logs)

    async def main() -> tuple[Summary, Collector]:
        daemon, stop, run, collector = await start_daemon(config)
        sender = can.Bus(channel=config.iface, interface="virtual", preserve_timestamps=True)
        try:
            await FixturePlayer(daemon, clock, sender, pty).play(epochs)
            await wait_for(lambda: "spoofing_detected" in collector.kinds(), 5, "the jump detected")
        finally:
            stop.set()
            sender.shutdown()
        return await asyncio.wait_for(run, 10), collector

    try:
        summary, _ = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        structlog.reset_defaults()
        pty.close()
    assert summary.counts["spoofing_detected"] == 1
    # started, the calibration and state events and spoofing_detected were lost before the
    # summary counted them; the summary after.
    states = sum(n for key, n in summary.counts.items() if key.startswith("state_"))
    lost = 2 + summary.counts["calibration_events"] + states
    assert summary.counts["events_write_failed"] == lost and summary.counts["events_written"] == 0
    failures = [r for r in json_log(logs) if r["event"] == "events_write_failed"]
    # Logged at the 1st, 2nd, 3rd, 10th, 100th ... loss.
    assert [r["events_lost"] for r in failures] == [n for n in (1, 2, 3, 10, 100) if n <= lost]
    assert failures[0]["error"] == os.strerror(errno.ENOSPC)


# -- 6. binary on the GPS port, and a CAN controller in trouble ---------------------------------


def ubx_packet(msg_class: int, msg_id: int, payload: bytes) -> bytes:
    """A u-blox UBX frame: sync 0xB5 0x62, class, id, length (LE), payload, 8-bit Fletcher checksum
    over class to payload (u-blox 8 / M8 protocol specification, UBX-13003221, section 32.4)."""
    body = bytes([msg_class, msg_id]) + struct.pack("<H", len(payload)) + payload
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return b"\xb5\x62" + body + bytes([ck_a, ck_b])


# A NAV-PVT-sized packet whose payload holds LF and '$' (bytes 0x0A and 0x24), as real ones do.
UBX_NAV_PVT = ubx_packet(0x01, 0x07, bytes(range(92)))


def play_until_detected(
    config: DaemonConfig,
    clock: SteppingClock,
    pty: Pty,
    epochs: list[Epoch],
    channel: str,
    *,
    started: Callable[[Daemon], object] | None = None,
    on_epoch: OnEpoch = lambda _s: None,
    encode: Callable[[list[str]], bytes] | None = None,
    gps_taken: Callable[[Daemon], int] | None = None,
) -> Summary:
    """An attack fixture through the daemon (CAN on a virtual bus, NMEA on the pty) until it is
    detected."""

    async def main() -> Summary:
        daemon, stop, run, collector = await start_daemon(config)
        if started is not None:
            started(daemon)
        sender = can.Bus(channel=channel, interface="virtual", preserve_timestamps=True)
        try:
            await FixturePlayer(daemon, clock, sender, pty).play(
                epochs, on_epoch=on_epoch, encode=encode, gps_taken=gps_taken
            )
            await wait_for(lambda: "spoofing_detected" in collector.kinds(), 5, "the jump detected")
        finally:
            stop.set()
            sender.shutdown()
        return await asyncio.wait_for(run, 10)

    try:
        return asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        pty.close()


def with_ubx(lines: list[str]) -> bytes:
    """The receiver in NMEA + UBX mode: a binary packet after every sentence."""
    return b"".join(f"{line}\r\n".encode() + UBX_NAV_PVT for line in lines)


def test_ubx_between_sentences_costs_no_sentence_and_the_attack_is_detected(tmp_path):
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("attack_jump", demo_frame_ids(), until_s=62.0)
    clock = SteppingClock(epochs[0].time_s)
    config = fixture_config(tmp_path, clock)
    summary = play_until_detected(config, clock, pty, epochs, config.iface, encode=with_ubx)
    counts = summary.counts
    sentences = sum(len(e.lines) for e in epochs)
    assert counts["spoofing_detected"] == 1
    assert counts["nmea_sentences"] == sentences and counts["bad_inputs"] == 0, counts
    # Every packet is taken whole, and says nothing of integrity: no noise, no bad input.
    assert counts["gps_ubx_frames"] == counts["ubx_frames"] == sentences, counts
    assert counts["gps_noise_bytes"] == 0 and "receiver_status" not in counts, counts


def with_spoofing_flag(lines: list[str]) -> bytes:
    """A receiver that says itself, in UBX-SEC-SIG after each sentence, that it is spoofed."""
    from pyubx2 import GET, UBXMessage

    flag = UBXMessage(
        "SEC", "SEC-SIG", GET, version=1, spfDetEnabled=1, spoofingState=2, jamDetEnabled=1
    ).serialize()
    return b"".join(f"{line}\r\n".encode() + flag for line in lines)


def test_a_receiver_that_says_it_is_spoofed_raises_the_alarm_live(tmp_path):
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("clean_urban", demo_frame_ids(), until_s=20.0)
    clock = SteppingClock(epochs[0].time_s)
    config = fixture_config(tmp_path, clock)
    summary = play_until_detected(
        config, clock, pty, epochs, config.iface, encode=with_spoofing_flag
    )
    counts = summary.counts
    assert counts["spoofing_detected"] == 1 and counts["receiver_alarming"] >= 1, counts
    assert counts["state_mitigated"] == 1 and counts["bad_inputs"] == 0, counts


def can_error_frame(error_class: int, controller: int = 0) -> can.Message:
    """What SocketCAN delivers (linux/can/error.h): the class in the ID, the controller's detail in
    data[1]."""
    return can.Message(
        is_error_frame=True,
        arbitration_id=error_class,
        is_extended_id=False,
        data=bytes([0, controller, 0, 0, 0, 0, 0, 0]),
    )


CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, CAN_ERR_CRTL_TX_PASSIVE = 0x004, 0x040, 0x100, 0x20


def test_error_passive_and_bus_off_mid_drive_are_reported_and_detection_goes_on(tmp_path):
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs = load_epochs("attack_jump", demo_frame_ids(), until_s=62.0)
    clock = SteppingClock(epochs[0].time_s)
    # No ID filter on the daemon's virtual bus: on SocketCAN the ID filters do not apply to error
    # frames (CAN_RAW_ERR_FILTER does), but python-can's software filter for virtual drops them.
    channel = f"faults-{uuid.uuid4().hex[:8]}"
    config = fixture_config(
        tmp_path,
        clock,
        iface=channel,
        can_bus_factory=lambda: can.Bus(channel=channel, interface="virtual"),
    )
    faults = {
        20.0: [can_error_frame(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE)] * 3,
        30.0: [can_error_frame(CAN_ERR_BUSOFF)],
        40.0: [can_error_frame(CAN_ERR_RESTARTED)],
    }
    statuses: dict[float, str] = {}
    holder: dict[str, Daemon] = {}

    def inject(drive_s: float) -> list[can.Message]:
        due = [t for t in faults if t <= drive_s]
        for at_s in (20.0, 30.0, 40.0):
            if at_s + 1.0 <= drive_s and at_s not in statuses:
                statuses[at_s] = holder["daemon"].status()
        return [message for t in due for message in faults.pop(t)]

    summary = play_until_detected(
        config,
        clock,
        pty,
        epochs,
        channel,
        on_epoch=inject,
        started=lambda daemon: holder.update(daemon=daemon),
    )
    counts = summary.counts
    assert "can bus error-passive" in statuses[20.0] and "can bus bus-off" in statuses[30.0], (
        statuses
    )
    assert "can bus error-active" in statuses[40.0], statuses
    # The vcan tier reads the status line with this pattern (tests/vcan/daemon_harness.py).
    assert re.search(r"(\d+) fixes, (\d+) frames, can (\w+), gps port (\w+)", statuses[30.0]), (
        statuses
    )
    assert counts["can_entered_error_passive"] == 1 and counts["can_entered_bus_off"] == 1, counts
    assert counts["can_entered_error_active"] == 1 and counts["can_error_frame"] == 5, counts
    assert counts["spoofing_detected"] == 1 and counts["bad_inputs"] == 0, counts


def test_an_events_fifo_whose_reader_stalls_loses_events_not_time(tmp_path):
    """--events on a FIFO: no reader fails the start at once; a reader that stops reading costs
    counted events once the pipe is full, and never blocks the loop."""
    fifo = tmp_path / "events"
    os.mkfifo(fifo)
    with pytest.raises(SourceError, match="cannot open events file"):
        JsonLinesFile(fifo)  # no reader: ENXIO, where a blocking open would hang the start
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        sink = JsonLinesFile(fifo)
        for n in range(3000):  # ~60 bytes each: more than a 64 KiB pipe holds
            sink.publish(GpsLost(time=float(n), last_fix_time=0.0))
        assert (
            sink.written > 0 and sink.write_failed > 0 and sink.written + sink.write_failed == 3000
        )
        received = b""
        with contextlib.suppress(BlockingIOError):  # until the pipe is empty
            while chunk := os.read(reader, 65536):
                received += chunk
        lines = received.decode().splitlines()
        assert len(lines) == sink.written and all(
            json.loads(x)["event"] == "gps_lost" for x in lines
        )
        sink.close()
    finally:
        os.close(reader)


def test_a_sink_that_always_fails_is_counted_and_logged_sparingly(tmp_path):
    class Broken:
        def publish(self, event: Event) -> None:
            raise RuntimeError("a sink bug")

    logs = io.StringIO()
    configure(json=True, stream=logs)
    try:
        daemon = Daemon(fixture_config(tmp_path, SteppingClock(0.0)), SdNotifier(None))
        healthy = Collector()
        daemon.sinks.extend([Broken(), healthy])
        daemon.publish([GpsLost(time=float(n), last_fix_time=0.0) for n in range(1000)])
    finally:
        structlog.reset_defaults()
    assert len(healthy.events) == 1000  # the one after it still gets everything
    assert daemon.summary().counts["sink_failures"] == 1000
    failures = [r for r in json_log(logs) if r["event"] == "sink_failed"]
    assert [r["count"] for r in failures] == [1, 2, 3, 10, 100, 1000] and "a sink bug" in failures[
        0
    ]["exception"]
