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
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

from canspoofd.daemon import Daemon, DaemonConfig
from canspoofd.decode import FrameDecoder
from canspoofd.events import Event, Summary
from canspoofd.fixtures import find_fixture
from canspoofd.profile import load_profile
from canspoofd.sdnotify import SdNotifier
from canspoofd.sources.logs import FrameRecord, read_can_log, read_nmea_file

from conftest import wait_for
from test_daemon_live import Pty

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "dbc" / "demo.toml"
BOOT_S = 1000.0  # the monotonic clock at the drive's start: any value, it only has to not step


class SteppingClock:
    """The daemon's clock in these tests: monotonic() follows the drive, wall() adds the steps so far."""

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
    frames = [r for r in read_can_log(fixture.can_log) if isinstance(r, FrameRecord) and r.frame_id in frame_ids]
    sentences = read_nmea_file(fixture.nmea)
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


Step = Callable[[float], None]  # called with the drive's seconds since start, before each epoch's lines


class FixturePlayer:
    """Plays epochs into a running daemon, one at a time, each taken whole before the clock moves."""

    def __init__(self, daemon: Daemon, clock: SteppingClock, sender: can.BusABC, pty: Pty) -> None:
        self.daemon, self.clock, self.sender, self.pty = daemon, clock, sender, pty
        self.frames_sent = 0
        self.sentences_sent = 0

    async def play(self, epochs: list[Epoch], *, on_epoch: Step = lambda _s: None,
                   encode: Callable[[list[str]], bytes] = lambda lines: "".join(f"{x}\r\n" for x in lines).encode()
                   ) -> None:
        daemon, clock = self.daemon, self.clock
        start_s = epochs[0].time_s
        for epoch in epochs:
            clock.drive_s = epoch.time_s
            for frame in epoch.frames:
                # What the kernel would have stamped: the wall clock when the frame came in.
                self.sender.send(can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False,
                                             timestamp=frame.time + clock.wall_step_s))
            # A step now falls between the kernel's stamp of these frames and the daemon's read.
            on_epoch(epoch.time_s - start_s)
            self.pty.write_bytes(encode(epoch.lines))
            self.frames_sent += len(epoch.frames)
            self.sentences_sent += len(epoch.lines)
            assert daemon.can is not None
            frames, sentences = self.frames_sent, self.sentences_sent
            deadline = time.monotonic() + 5.0
            # Polled every millisecond, not wait_for's 10: there are 750 epochs to a drive.
            while daemon.can.frames < frames or daemon.engine.counts["nmea_sentences"] < sentences:
                assert time.monotonic() < deadline, f"epoch at {epoch.time_s - start_s:.1f} s not taken"
                await asyncio.sleep(0.001)


def fixture_config(tmp_path: Path, clock: SteppingClock, **overrides) -> DaemonConfig:
    settings = dict(profile=load_profile(DEMO), iface=f"faults-{uuid.uuid4().hex[:8]}",
                    gps=str(tmp_path / "gps"), can_interface="virtual", alert_socket=None, log_events=False,
                    clock=clock)
    settings.update(overrides)
    return DaemonConfig(**settings)  # type: ignore[arg-type]


async def start_daemon(config: DaemonConfig) -> tuple[Daemon, asyncio.Event, asyncio.Task[Summary], Collector]:
    daemon = Daemon(config, SdNotifier(None))
    stop = asyncio.Event()
    run = asyncio.create_task(daemon.serve(stop))
    await wait_for(lambda: daemon.gps is not None and daemon.can is not None or run.done(), 10, "daemon open")
    assert not run.done(), run
    collector = Collector()
    daemon.sinks.append(collector)
    return daemon, stop, run, collector


def frame_ids(config: DaemonConfig) -> set[int]:
    return {int(f["can_id"]) for f in FrameDecoder(config.profile).can_filters()}


# -- 1. the system clock steps mid-drive ----------------------------------------------------------

WALL_STEPS_S = {20.0: +1.0, 35.0: +2.5, 50.0: +5.0, 65.0: -0.5, 80.0: -2.0, 95.0: -5.0}


def test_wall_clock_steps_raise_no_alarm_and_drop_nothing(tmp_path):
    """NTP steps of +1, +2.5, +5, -0.5, -2 and -5 s during a clean drive: no alarm, no bad input."""
    pty = Pty()
    (tmp_path / "gps").symlink_to(pty.name)
    epochs_start = load_epochs("clean_urban", {0}, until_s=0.0)[0].time_s
    clock = SteppingClock(epochs_start)
    config = fixture_config(tmp_path, clock)
    epochs = load_epochs("clean_urban", frame_ids(config), until_s=110.0)
    steps = dict(WALL_STEPS_S)

    def step(drive_s: float) -> None:
        for at_s in [t for t in steps if t <= drive_s]:
            clock.wall_step_s += steps.pop(at_s)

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
