"""The soak: hours of simulated driving through the live daemon, faster than real time.

A day of driving is a string of trips (``canspoofd simulate``, one seed each,
urban and highway in turn, a GPS jump in every other trip), each followed by
the car parked for ``PARK_S`` (no CAN, no NMEA). Each trip is simulated in a
child process into a candump log and an NMEA file, then streamed into an
in-process ``canspoofd.live.daemon.Daemon`` through its real sources: CAN frames
on a python-can virtual bus (``DaemonConfig.can_bus_factory``), NMEA lines
written to a pty that the daemon opens as its GPS port, events to a JSON-lines
file and the alert socket, learning to a state directory.

The daemon's clock (``DaemonConfig.clock``) is the drive's own time: the
feeder sets it to each input's time before handing the input over and waits
until the daemon has taken it, and is paced to run ``--speedup`` times faster
than real time (slower if the machine cannot keep up: the figure printed is
the speed reached). A clock tied to real time instead would turn every stall
of a shared machine, multiplied by the speedup, into a late receive stamp,
which the clock test rightly reads as a time push. So the daemon sees the same
stamps however loaded the machine is, and its alarms must equal those of an
offline replay (``canspoofd.offline.replay.replay``, one Engine over every trip, in a
child process) of the same files.

Every simulated minute it samples the process's RSS (/proc/self/status),
open descriptors (/proc/self/fd) and asyncio tasks; at the end it prints them,
the alarms of both, and exits non-zero if RSS grew or passed ``--max-rss-mb``,
descriptors or tasks grew, or the alarms differ.

    python bench/soak.py --hours 24 --speedup 10     # make soak
    python bench/soak.py --hours 1                   # an hour of driving, ~6 min at 10x
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can

    from canspoofd.core.decode import FrameDecoder
    from canspoofd.live.daemon import Daemon

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "dbc" / "demo.toml"
CANSPOOFD = Path(sys.executable).with_name("canspoofd")
START_TIME = 1767225600.0  # 2026-01-01T00:00:00Z, the simulator's default
TRIP_S = 1200.0
PARK_S = 30.0  # longer than can_timeout_s and gps_timeout_s: each trip starts afresh
LATENCY_S = 0.05  # a line is received this long after its epoch (a 9600-baud RMC + GGA)
SAMPLE_EVERY_S = 60.0  # simulated seconds between resource samples
WARM_UP_S = 600.0  # samples before this are the start-up, not growth
RSS_GROWTH_LIMIT_KB = 2048
ALARM_TIME_TOLERANCE_S = 0.2  # live alarms are stamped LATENCY_S after the replayed ones
# A live engine clears about a second before or after a replaying one: its fix times are receive
# stamps and its epochs come from the receiver's UTC less the learned offset.
CLEAR_TIME_TOLERANCE_S = 2.0


class DriveClock:
    """A ``sources.clock.Clock`` on the drive's time, set by the feeder: monotonic() == wall()."""

    def __init__(self, start_s: float) -> None:
        self.now_s = start_s

    def monotonic(self) -> float:
        return self.now_s

    def wall(self) -> float:
        return self.now_s


@dataclass(frozen=True, slots=True)
class Trip:
    index: int
    start_time: float
    seed: int
    scenario: str
    attack_start_s: float | None  # a 50 m jump for 60 s from here, or none

    def simulate_args(self, prefix: Path) -> list[str]:
        args = [
            str(CANSPOOFD),
            "simulate",
            "--out",
            str(prefix),
            "--profile",
            str(PROFILE),
            "--scenario",
            self.scenario,
            "--duration",
            f"{TRIP_S:g}",
            "--seed",
            str(self.seed),
            "--start-time",
            repr(self.start_time),
        ]
        if self.attack_start_s is not None:
            args += [
                "--attack",
                "jump",
                "--attack-start",
                repr(self.attack_start_s),
                "--attack-duration",
                "60",
                "--jump-m",
                "50",
            ]
        return args


def trips(hours: float, seed: int) -> Iterator[Trip]:
    n = max(1, round(hours * 3600.0 / (TRIP_S + PARK_S)))
    for k in range(n):
        attack = 300.0 + (k * 211.0) % 600.0 if k % 2 == 1 else None
        yield Trip(
            k, START_TIME + k * (TRIP_S + PARK_S), seed + k, ("urban", "highway")[k % 2], attack
        )


@dataclass(slots=True)
class Sample:
    sim_s: float
    rss_kb: int
    anon_kb: int
    fds: int
    tasks: int


def _status_kb(field_name: str) -> int:
    match = re.search(rf"^{field_name}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.M)
    return int(match.group(1)) if match else -1


def sample(sim_s: float) -> Sample:
    return Sample(
        sim_s,
        _status_kb("VmRSS"),
        _status_kb("RssAnon"),
        len(os.listdir("/proc/self/fd")),
        len(asyncio.all_tasks()),
    )


@dataclass(slots=True)
class SoakResult:
    samples: list[Sample] = field(default_factory=list)
    live_alarms: list[tuple[str, float, str]] = field(default_factory=list)
    offline_alarms: list[tuple[str, float, str]] = field(default_factory=list)
    inputs: int = 0
    sim_s: float = 0.0
    real_s: float = 0.0
    summary_counts: dict[str, int] = field(default_factory=dict)


# -- the feeder ---------------------------------------------------------------------------------


def _frames(path: Path, wanted: frozenset[int]) -> Iterator[tuple[float, int, bytes]]:
    """(time, id, data) of the candump lines whose ID the daemon's filters pass."""
    pattern = re.compile(r"^\((\d+\.\d+)\) \S+ ([0-9A-F]+)#([0-9A-F]*)$")
    with path.open() as handle:
        for line in handle:
            match = pattern.match(line.strip())
            if match and int(match.group(2), 16) in wanted:
                yield float(match.group(1)), int(match.group(2), 16), bytes.fromhex(match.group(3))


def _epochs(path: Path) -> Iterator[tuple[float, list[str]]]:
    """(receiver time, the epoch's lines), by the NMEA file reader's own stamps."""
    from canspoofd.sources.logs import read_nmea_file

    current: list[str] = []
    current_time: float | None = None
    for record in read_nmea_file(path):
        if current_time is not None and record.time != current_time:
            yield current_time, current
            current = []
        current_time = record.time
        current.append(record.line)
    if current_time is not None:
        yield current_time, current


class Feeder:
    def __init__(
        self,
        daemon: Daemon,
        clock: DriveClock,
        sender: can.BusABC,
        pty_master: int,
        speedup: float,
        result: SoakResult,
    ) -> None:
        self.daemon, self.clock, self.sender, self.master = daemon, clock, sender, pty_master
        self.speedup, self.result = speedup, result
        self.frames_sent = 0
        self.lines_sent = 0
        self._real0 = time.monotonic()
        self._sim0 = clock.now_s
        self._next_sample = clock.now_s
        self._next_progress = time.monotonic()

    async def _advance(self, to_s: float) -> None:
        """Set the clock to ``to_s`` once real time allows it at the pace asked for."""
        ahead_s = (to_s - self._sim0) / self.speedup - (time.monotonic() - self._real0)
        if ahead_s > 0:
            await asyncio.sleep(ahead_s)
        self.clock.now_s = max(self.clock.now_s, to_s)
        while self.clock.now_s >= self._next_sample:
            self.result.samples.append(sample(self._next_sample - START_TIME))
            self._next_sample += SAMPLE_EVERY_S
        if time.monotonic() >= self._next_progress:
            self._next_progress = time.monotonic() + 10.0
            s = self.result.samples[-1] if self.result.samples else None
            elapsed = time.monotonic() - self._real0
            print(
                f"  sim {(self.clock.now_s - START_TIME) / 3600.0:6.3f} h  real {elapsed:7.1f} s  "
                f"x{(self.clock.now_s - self._sim0) / max(elapsed, 1e-9):5.1f}  "
                f"rss {s.rss_kb / 1024 if s else 0:5.1f} MB  fds {s.fds if s else 0}  "
                f"tasks {s.tasks if s else 0}",
                file=sys.stderr,
                flush=True,
            )

    async def _taken(self, what: str, target: int) -> None:
        """Wait until the daemon's engine has counted ``target`` of ``what`` (frames, sentences)."""
        deadline = time.monotonic() + 10.0
        counts = self.daemon.engine.counts
        while counts[what] < target:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the daemon took {counts[what]} {what}, {target} were sent")
            await asyncio.sleep(0 if counts[what] >= target - 2 else 0.0005)

    async def trip(self, log: Path, nmea: Path) -> None:
        import can

        frames = _frames(log, _filter_ids(self.daemon.decoder))
        pending = next(frames, None)
        frames0 = self.daemon.engine.counts["frames"] - self.frames_sent
        lines0 = self.daemon.engine.counts["nmea_sentences"] - self.lines_sent
        for epoch_s, lines in _epochs(nmea):
            received = epoch_s + LATENCY_S
            await self._advance(received)
            while pending is not None and pending[0] <= received:
                t, frame_id, data = pending
                self.sender.send(
                    can.Message(
                        timestamp=t, arbitration_id=frame_id, data=data, is_extended_id=False
                    )
                )
                self.frames_sent += 1
                pending = next(frames, None)
            await self._taken("frames", frames0 + self.frames_sent)
            os.write(self.master, "".join(line + "\r\n" for line in lines).encode())
            self.lines_sent += len(lines)
            await self._taken("nmea_sentences", lines0 + self.lines_sent)
        while pending is not None:
            await self._advance(pending[0])
            t, frame_id, data = pending
            self.sender.send(
                can.Message(timestamp=t, arbitration_id=frame_id, data=data, is_extended_id=False)
            )
            self.frames_sent += 1
            pending = next(frames, None)
        await self._taken("frames", frames0 + self.frames_sent)


def _filter_ids(decoder: FrameDecoder) -> frozenset[int]:
    """The IDs the daemon's bus filters pass (the demo car's messages are all 11-bit)."""
    return frozenset(int(f["can_id"]) for f in decoder.can_filters())


# -- the offline replay (a child process) --------------------------------------------------------


def offline_worker() -> int:
    """Read trip prefixes on stdin, replay each into one Engine, print its alarms as JSON lines."""
    from canspoofd.core.decode import FrameDecoder
    from canspoofd.core.engine import DEFAULT_DETECTOR, Engine
    from canspoofd.model.events import SpoofingCleared, SpoofingDetected
    from canspoofd.model.profile import load_profile
    from canspoofd.offline.replay import replay

    profile = load_profile(PROFILE)
    engine = Engine(profile=profile, decoder=FrameDecoder(profile), detector_name=DEFAULT_DETECTOR)
    for line in sys.stdin:
        prefix = Path(line.strip())
        log, nmea = prefix.with_name(prefix.name + ".log"), prefix.with_name(prefix.name + ".nmea")
        for event in replay(engine, log, nmea):
            if isinstance(event, (SpoofingDetected, SpoofingCleared)):
                print(event.to_json(), flush=True)
        for path in (log, nmea, prefix.with_name(prefix.name + ".json")):
            path.unlink(missing_ok=True)
        print(json.dumps({"event": "trip_done", "prefix": str(prefix)}), flush=True)
    return 0


def _alarm(event: dict[str, object]) -> tuple[str, float, str]:
    return str(event["event"]), float(event["time"]), str(event.get("test", ""))  # type: ignore[arg-type]


# -- the soak -----------------------------------------------------------------------------------


async def soak(hours: float, speedup: float, seed: int, workdir: Path) -> SoakResult:
    import can

    from canspoofd.live.daemon import Daemon, DaemonConfig
    from canspoofd.live.sdnotify import SdNotifier
    from canspoofd.model.profile import load_profile
    from canspoofd.sources.can_bus import Backoff

    result = SoakResult()
    plan = list(trips(hours, seed))
    channel = f"canspoofd-soak-{uuid.uuid4().hex[:8]}"
    master, slave = os.openpty()
    gps_link = workdir / "gps"
    gps_link.symlink_to(os.ttyname(slave))
    clock = DriveClock(plan[0].start_time - 1.0)
    profile = load_profile(PROFILE)

    def bus_factory() -> can.BusABC:
        return can.Bus(channel=channel, interface="virtual")

    config = DaemonConfig(
        profile=profile,
        iface=channel,
        gps=str(gps_link),
        can_interface="virtual",
        alert_socket=workdir / "alerts.sock",
        events_path=workdir / "events.jsonl",
        state_dir=workdir / "state",
        log_events=False,
        can_backoff=Backoff(0.05, 0.2),
        gps_backoff=Backoff(0.05, 0.2),
        can_bus_factory=bus_factory,
        clock=clock,
    )
    daemon = Daemon(config, SdNotifier(None))
    stop = asyncio.Event()
    serving = asyncio.create_task(daemon.serve(stop))
    deadline = time.monotonic() + 10.0
    while daemon.gps is None or daemon.can is None or daemon.gps.state != "up":
        if serving.done() or time.monotonic() > deadline:
            serving.result()
            raise RuntimeError("the daemon did not come up")
        await asyncio.sleep(0.01)
    sender = can.Bus(channel=channel, interface="virtual", preserve_timestamps=True)
    worker = subprocess.Popen(
        [sys.executable, __file__, "--offline-worker"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert worker.stdin is not None and worker.stdout is not None
    worker_lines: list[str] = []
    drain = threading.Thread(target=lambda: worker_lines.extend(worker.stdout), daemon=True)  # type: ignore[arg-type]
    drain.start()
    feeder = Feeder(daemon, clock, sender, master, speedup, result)
    real0 = time.monotonic()
    simulating = _simulate(plan[0], workdir)
    try:
        for k, trip in enumerate(plan):
            prefix = workdir / f"trip{trip.index:03d}"
            if simulating.wait() != 0:
                raise RuntimeError(f"canspoofd simulate failed for trip {trip.index}")
            if k + 1 < len(plan):  # the next trip is simulated while this one is driven
                simulating = _simulate(plan[k + 1], workdir)
            await feeder.trip(
                prefix.with_name(prefix.name + ".log"), prefix.with_name(prefix.name + ".nmea")
            )
            worker.stdin.write(f"{prefix}\n")
            worker.stdin.flush()
            await feeder._advance(trip.start_time + TRIP_S + PARK_S - 1.0)  # parked
        result.sim_s = clock.now_s - plan[0].start_time
        result.real_s = time.monotonic() - real0
        result.samples.append(sample(clock.now_s - START_TIME))
    finally:
        stop.set()
        summary = await serving
        sender.shutdown()
        os.close(master)
        os.close(slave)
        worker.stdin.close()
    result.summary_counts = dict(summary.counts)
    result.inputs = feeder.frames_sent + feeder.lines_sent
    worker.wait()
    drain.join()
    for line in worker_lines:
        event = json.loads(line)
        if event["event"] != "trip_done":
            result.offline_alarms.append(_alarm(event))
    for line in (workdir / "events.jsonl").read_text().splitlines():
        event = json.loads(line)
        if event["event"] in ("spoofing_detected", "spoofing_cleared"):
            result.live_alarms.append(_alarm(event))
    return result


def _simulate(trip: Trip, workdir: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        trip.simulate_args(workdir / f"trip{trip.index:03d}"), stdout=subprocess.DEVNULL
    )


def same_alarms(live: list[tuple[str, float, str]], offline: list[tuple[str, float, str]]) -> bool:
    """The same detections (kind, test, time within ALARM_TIME_TOLERANCE_S) and clears."""

    def close(a: tuple[str, float, str], b: tuple[str, float, str]) -> bool:
        tolerance = (
            ALARM_TIME_TOLERANCE_S if a[0] == "spoofing_detected" else CLEAR_TIME_TOLERANCE_S
        )
        return a[0] == b[0] and a[2] == b[2] and abs(a[1] - b[1]) <= tolerance

    return len(live) == len(offline) and all(
        close(a, b) for a, b in zip(live, offline, strict=True)
    )


def report(result: SoakResult, *, max_rss_mb: float, speedup: float) -> list[str]:
    """Print the figures; return what failed."""
    failures: list[str] = []
    samples = result.samples
    steady = [s for s in samples if s.sim_s >= samples[0].sim_s + WARM_UP_S] or samples
    rss = [s.rss_kb for s in samples]
    print(
        f"soak: {result.sim_s / 3600.0:.2f} h simulated in {result.real_s:.0f} s real "
        f"(x{result.sim_s / max(result.real_s, 1e-9):.1f}, asked x{speedup:g}), "
        f"{result.inputs} inputs, "
        f"{len(samples)} samples"
    )
    print(
        f"  RSS: start {rss[0] / 1024:.1f} MB, after warm-up {steady[0].rss_kb / 1024:.1f} MB, "
        f"max {max(rss) / 1024:.1f} MB, end {rss[-1] / 1024:.1f} MB "
        f"(anonymous: {steady[0].anon_kb / 1024:.1f} "
        f"-> {samples[-1].anon_kb / 1024:.1f} MB)"
    )
    print(
        f"  descriptors: {min(s.fds for s in samples)}..{max(s.fds for s in samples)} "
        f"(steady {min(s.fds for s in steady)}..{max(s.fds for s in steady)}); asyncio tasks: "
        f"{min(s.tasks for s in samples)}..{max(s.tasks for s in samples)}"
    )
    print(f"  alarms: live {len(result.live_alarms)}, offline replay {len(result.offline_alarms)}")
    for live, offline in zip(result.live_alarms, result.offline_alarms, strict=False):
        print(
            f"    live {live[0]:18} {live[1] - START_TIME:10.2f} s {live[2]:15} "
            f"| offline {offline[0]:18} "
            f"{offline[1] - START_TIME:10.2f} s {offline[2]:15} | {live[1] - offline[1]:+6.2f} s"
        )
    for extra in result.live_alarms[len(result.offline_alarms) :]:
        print(f"    live only: {extra}")
    for extra in result.offline_alarms[len(result.live_alarms) :]:
        print(f"    offline only: {extra}")
    interesting = {
        k: v
        for k, v in result.summary_counts.items()
        if k
        in (
            "fixes",
            "fixes_tested",
            "frames",
            "nmea_sentences",
            "bad_inputs",
            "internal_errors",
            "can_stamps_clamped",
            "gps_lost",
            "can_outages",
            "alerts",
        )
    }
    print(f"  daemon summary: {interesting}")
    if max(rss) > max_rss_mb * 1024:
        failures.append(f"RSS {max(rss) / 1024:.1f} MB over {max_rss_mb:g} MB")
    if steady[-1].rss_kb - steady[0].rss_kb > RSS_GROWTH_LIMIT_KB:
        failures.append(
            f"RSS grew {(steady[-1].rss_kb - steady[0].rss_kb) / 1024:.1f} MB after warm-up"
        )
    # The harness's own children (the simulator, the replay worker) hold a pipe or two at times:
    # growth is the last third never going back down to the first third's level.
    third = max(1, len(steady) // 3)
    for name in ("fds", "tasks"):
        first, last = (
            [getattr(s, name) for s in steady[:third]],
            [getattr(s, name) for s in steady[-third:]],
        )
        if min(last) > max(first):
            failures.append(
                f"{'descriptors' if name == 'fds' else 'asyncio tasks'} grew "
                f"({min(first)}..{max(first)} -> {min(last)}..{max(last)})"
            )
    if not same_alarms(result.live_alarms, result.offline_alarms):
        failures.append("the daemon's alarms differ from the offline replay's")
    if not result.live_alarms:
        failures.append("no alarm at all: the attacks went unseen")
    return failures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--hours", type=float, default=24.0, help="simulated hours of driving (default 24)"
    )
    parser.add_argument(
        "--speedup", type=float, default=10.0, help="times faster than real time (default 10)"
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--max-rss-mb", type=float, default=60.0)
    parser.add_argument("--samples", type=Path, help="write every minute's sample here (CSV)")
    parser.add_argument("--offline-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.offline_worker:
        return offline_worker()
    with tempfile.TemporaryDirectory(prefix="canspoofd-soak-") as tmp:
        result = asyncio.run(soak(args.hours, args.speedup, args.seed, Path(tmp)))
    if args.samples is not None:
        args.samples.write_text(
            "sim_s,rss_kb,rss_anon_kb,fds,tasks\n"
            + "".join(
                f"{s.sim_s:.0f},{s.rss_kb},{s.anon_kb},{s.fds},{s.tasks}\n" for s in result.samples
            )
        )
    failures = report(result, max_rss_mb=args.max_rss_mb, speedup=args.speedup)
    for failure in failures:
        print(f"FAIL: {failure}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
