"""Live cost: the real daemon process's CPU at a fully loaded 500 kbit/s bus, and its latency.

``canspoofd --iface ... --gps PTY --alert-socket SOCK --positions`` runs as a child process. This
script plays a simulated urban drive into it at its recorded pace:

* CAN: the drive's frames (about 250/s, 150 of them speed and steering) plus filler frames of
  IDs the profile does not decode, ``--frames-per-s`` in all (4,000/s: a 500 kbit/s bus full of
  8-byte standard frames, about 125 bits each with stuffing). The filler comes from a process
  of its own (cangen on vcan0), so a sender starved on a loaded machine thins the bus instead
  of delaying the drive's CAN behind its GPS; the drive's lag is printed.
  ``--bus udp_multicast`` (the host) sends them on python-can's ``udp_multicast`` interface,
  which crosses processes (the ``virtual`` one is in-process only). Its receive filters run in
  the daemon's own python-can, so every filler frame costs the daemon a read and a msgpack
  decode that a kernel filter would spare it (``--send passing`` sends only what a kernel
  filter would pass). ``--bus vcan`` (inside ``tests/vcan/run``) sends raw frames on SocketCAN
  ``vcan0``, where the daemon's filters are the kernel's.
* GPS: the drive's RMC + GGA epochs (5 Hz), one write per epoch, into a pty the daemon opens as
  its receiver; every ``JUMP_CYCLE_S`` the fixes jump ``JUMP_M`` north for ``JUMP_FOR_S``
  (``--no-jumps``: a clean drive, every fix timed while the GPS is trusted).

Measured, after ``--warmup-s``, over ``--duration-s``:

* CPU: the daemon's utime + stime from /proc/PID/stat, as % of one core of wall time.
* Latency per fix: from the write of an epoch into the pty to the arrival, on the alert socket,
  of that fix's ``position`` event (a trusted fix's, ``source == "gps"``). Per alert: from the
  write of the epoch before a ``spoofing_detected`` / ``spoofing_cleared`` to its arrival. One
  thread writes and reads (``select``), on CLOCK_MONOTONIC, which both processes share.

A pure-python loop's CPU time is printed too: run the same script on the host and in the VM and
their ratio is the VM's slowdown (``bench/live_cost_vm.sh`` does both).

    .venv/bin/python bench/live_cost.py                 # host, udp_multicast, 4,000 frames/s
    .venv/bin/python bench/live_cost.py --send passing  # only what a kernel filter passes
    bench/live_cost_vm.sh                               # the vcan tier (qemu VM), its slowdown
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import select
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from _drives import CANSPOOFD, PROFILE, cached_urban_drive  # bench/ is the script's path

MULTICAST_GROUP = "239.74.163.2"  # python-can's default IPv4 group for udp_multicast
VCAN = "vcan0"
FILLER_ID = "7E0"  # not one the demo profile decodes
FILLER_GAP_MS = 10.0
GOAL_CPU_PERCENT = 2.0
GOAL_P99_MS = 5.0
JUMP_CYCLE_S = 90.0
JUMP_AT_S = 30.0  # into each cycle
JUMP_FOR_S = 20.0
JUMP_M = 50.0
METRES_PER_DEG_LAT = 111_320.0
TICK_S = 0.002  # CAN frames due are sent in batches this often
MAX_BATCH = 64
CLK_TCK = os.sysconf("SC_CLK_TCK")
LOOP_N = 3_000_000


def cpu_loop_s() -> float:
    """CPU seconds of a fixed pure-python loop, best of 3: the host/VM slowdown's yardstick."""
    best = float("inf")
    for _ in range(3):
        start = time.process_time()
        total = 0
        for i in range(LOOP_N):
            total += i * i % 7
        best = min(best, time.process_time() - start)
    return best


# -- the drive ------------------------------------------------------------------------------------


def simulated_drive(duration_s: float, seed: int) -> Path:
    """PREFIX of a cached ``canspoofd simulate`` urban drive (PREFIX.log, PREFIX.nmea)."""
    return cached_urban_drive(f"live_urban_{duration_s:g}s_seed{seed}", duration_s, seed)


@dataclass(frozen=True, slots=True)
class Frame:
    offset_s: float  # from the drive's start
    can_id: int
    data: bytes


def drive_frames(log: Path) -> tuple[float, list[Frame]]:
    """The drive's start time and its candump -L frames."""
    frames: list[Frame] = []
    start: float | None = None
    with log.open() as handle:
        for line in handle:
            stamp, _, body = line.split()
            t = float(stamp.strip("()"))
            start = t if start is None else start
            ident, data = body.split("#", 1)
            frames.append(Frame(t - start, int(ident, 16), bytes.fromhex(data)))
    assert start is not None, f"{log} has no frames"
    return start, frames


def _shift_north(line: str, metres: float) -> str:
    """An RMC or GGA sentence with its latitude moved north, checksum redone."""
    import pynmea2

    msg = pynmea2.parse(line)
    index = type(msg).name_to_idx["lat"]
    lat = float(msg.latitude) + metres / METRES_PER_DEG_LAT
    degrees = int(lat)
    msg.data[index] = f"{degrees:02d}{(lat - degrees) * 60.0:08.5f}"
    return str(msg)


def drive_epochs(nmea: Path, start: float, *, jumps: bool) -> list[tuple[float, bytes]]:
    """The receiver's epochs as (offset from the drive's start, the bytes of one write), with the
    repeated jump in them."""
    from canspoofd.sources.logs import read_nmea_file

    epochs: list[tuple[float, list[str]]] = []
    for record in read_nmea_file(nmea):
        if epochs and epochs[-1][0] == record.time - start:
            epochs[-1][1].append(record.line)
        else:
            epochs.append((record.time - start, [record.line]))
    out = []
    for offset_s, lines in epochs:
        if jumps and JUMP_AT_S <= offset_s % JUMP_CYCLE_S < JUMP_AT_S + JUMP_FOR_S:
            lines = [_shift_north(line, JUMP_M) for line in lines]
        out.append((offset_s, "".join(line + "\r\n" for line in lines).encode()))
    return out


def decoded_ids() -> set[int]:
    from canspoofd.core.decode import FrameDecoder
    from canspoofd.model.profile import load_profile

    return {int(f["can_id"]) for f in FrameDecoder(load_profile(PROFILE)).can_filters()}


# -- the buses ------------------------------------------------------------------------------------


class UdpSender:
    def __init__(self) -> None:
        import can

        self._can = can
        self.bus = can.Bus(channel=MULTICAST_GROUP, interface="udp_multicast")

    def send(self, frame: Frame) -> None:
        self.bus.send(
            self._can.Message(
                arbitration_id=frame.can_id,
                data=frame.data,
                is_extended_id=False,
                timestamp=time.time(),
            )
        )

    def close(self) -> None:
        self.bus.shutdown()


class VcanSender:
    FORMAT = struct.Struct("=IB3x8s")  # struct can_frame

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.bind((VCAN,))

    def send(self, frame: Frame) -> None:
        packed = self.FORMAT.pack(frame.can_id, len(frame.data), frame.data.ljust(8, b"\0"))
        while True:
            try:
                self.sock.send(packed)
                return
            except OSError:  # ENOBUFS: the queue is full for a moment
                time.sleep(0.0005)

    def close(self) -> None:
        self.sock.close()


# -- the run --------------------------------------------------------------------------------------


def bus_frames(bus: str) -> int:
    """Frames sent on vcan0 so far (the kernel's count); 0 where there is no such interface."""
    path = Path(f"/sys/class/net/{VCAN}/statistics/tx_packets")
    return int(path.read_text()) if bus == "vcan" and path.exists() else 0


def sent_between(samples: list[tuple[float, ...]], start: float, end: float) -> int:
    """Frames the filler sent between two monotonic times, from its once-a-second counts."""

    def at(t: float) -> float:
        before = [n for when, n in samples if when <= t]
        return before[-1] if before else 0.0

    return int(at(end) - at(start))


def filler_process(rate_per_s: float) -> int:
    """Send undecoded frames on the udp_multicast bus at ``rate_per_s`` until SIGTERM, printing
    "monotonic_time frames_sent" once a second and at the end."""
    import can

    bus = can.Bus(channel=MULTICAST_GROUP, interface="udp_multicast")
    messages = [
        can.Message(arbitration_id=0x300 + k, data=bytes([k] * 8), is_extended_id=False)
        for k in range(40)
    ]
    stopping: list[bool] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    start = next_report = time.monotonic()
    sent = 0
    while not stopping:
        now = time.monotonic()
        due = int((now - start) * rate_per_s)
        while sent < due and not stopping:
            message = messages[sent % len(messages)]
            message.timestamp = time.time()
            bus.send(message)
            sent += 1
        if now >= next_report:
            print(f"{now} {sent}", flush=True)
            next_report += 1.0
        time.sleep(FILLER_GAP_MS / 1000.0)
    print(f"{time.monotonic()} {sent}", flush=True)
    bus.shutdown()
    return 0


def cpu_ticks(pid: int) -> tuple[int, int]:
    """(user, system) clock ticks of the process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]), int(fields[12])  # utime, stime (fields 14 and 15)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return -1


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


@dataclass
class Result:
    bus: str
    frames_per_s: float
    sent_frames: int
    daemon_frames: int
    cpu_percent: float
    system_cpu_percent: float  # the kernel's share of it
    fix_latency_ms: list[float]
    alert_latency_ms: list[float]
    epochs: int
    unmatched_epochs: int
    peak_rss_mb: float
    loop_s: float
    loadavg: str
    alerts: list[str]
    can_lag_s: float


def drive_s(args: argparse.Namespace) -> float:
    return args.warmup_s + args.duration_s + 10.0


def run(args: argparse.Namespace) -> Result:
    prefix = simulated_drive(drive_s(args), args.seed)
    start, frames = drive_frames(prefix.with_suffix(".log"))
    decoded = decoded_ids()
    filler_per_s = 0.0
    if args.send == "bus":
        # The filler comes from a process of its own (cangen on vcan0), so that a sender falling
        # behind on a loaded machine thins the bus rather than delaying the drive's CAN behind
        # its GPS (which the detector would rightly flag).
        filler_per_s = args.frames_per_s - len(frames) / frames[-1].offset_s
    else:
        frames = [f for f in frames if f.can_id in decoded]
    epochs = drive_epochs(prefix.with_suffix(".nmea"), start, jumps=args.jumps)
    end_s = args.warmup_s + args.duration_s

    work = Path(tempfile.mkdtemp(prefix="live_cost."))
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    link = work / "gps"
    os.symlink(os.ttyname(slave), link)
    alert_path = work / "alerts.sock"
    iface = MULTICAST_GROUP if args.bus == "udp_multicast" else VCAN
    can_interface = "udp_multicast" if args.bus == "udp_multicast" else "socketcan"
    profiler = ["-m", "cProfile", "-o", str(args.cprofile)] if args.cprofile else []
    argv = [
        sys.executable,
        *profiler,
        str(CANSPOOFD),
        "--iface",
        iface,
        "--can-interface",
        can_interface,
        "--gps",
        str(link),
        "--profile",
        str(PROFILE),
        "--alert-socket",
        str(alert_path),
        *(["--positions"] if args.positions else []),
    ]
    sender: UdpSender | VcanSender = UdpSender() if args.bus == "udp_multicast" else VcanSender()
    log = (work / "daemon.log").open("wb")
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + args.start_timeout_s
        while not alert_path.exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(
                    f"daemon did not start: {(work / 'daemon.log').read_text()[-2000:]}"
                )
            time.sleep(0.1)
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(str(alert_path))
        client.setblocking(False)

        received: list[tuple[float, bytes]] = []
        pending = b""
        writes: list[float] = []  # monotonic time of each epoch's write, in order
        i_can = i_gps = 0
        lag_s = 0.0  # how far the drive's CAN fell behind its schedule
        filler_sent: list[tuple[float, ...]] = []  # udp filler: (monotonic time, frames sent)
        filler: subprocess.Popen[bytes] | None = None
        if filler_per_s > 0 and args.bus == "vcan":
            # Bursts every 10 ms: a TCG guest cannot sleep a quarter of a millisecond per frame.
            burst = max(1, round(filler_per_s * FILLER_GAP_MS / 1000.0))
            cangen = ["cangen", VCAN, "-g", f"{FILLER_GAP_MS:g}", "-c", str(burst), "-p", "10"]
            filler = subprocess.Popen([*cangen, "-I", FILLER_ID, "-L", "8", "-D", "i"])
        elif filler_per_s > 0:
            filler = subprocess.Popen(
                [sys.executable, __file__, "--filler-process", f"{filler_per_s:g}"],
                stdout=subprocess.PIPE,
            )
        cpu_start = cpu_end = (0, 0)
        bus_start = bus_end = 0
        wall_start = wall_end = 0.0
        base = time.monotonic() + 0.2
        next_tick = base
        while True:
            now = time.monotonic()
            if now >= next_tick:
                due = now - base
                batch_end = min(i_can + MAX_BATCH, len(frames))
                while i_can < batch_end and frames[i_can].offset_s <= due:
                    sender.send(frames[i_can])
                    lag_s = max(lag_s, now - base - frames[i_can].offset_s)
                    i_can += 1
                # A sender behind its schedule carries on at once, but lets the GPS have its turn.
                behind = i_can == batch_end < len(frames)
                next_tick = now if behind else now + TICK_S
            if i_gps < len(epochs) and epochs[i_gps][0] <= now - base:
                writes.append(time.monotonic())
                os.write(master, epochs[i_gps][1])
                i_gps += 1
            if not wall_start and now - base >= args.warmup_s:
                wall_start, cpu_start = time.monotonic(), cpu_ticks(proc.pid)
                i_can_start, writes_start, bus_start = i_can, len(writes), bus_frames(args.bus)
            if now - base >= end_s:
                wall_end, cpu_end = time.monotonic(), cpu_ticks(proc.pid)
                bus_end = bus_frames(args.bus)
                break
            gps_due = base + epochs[i_gps][0] if i_gps < len(epochs) else next_tick
            timeout = max(0.0, min(next_tick, gps_due) - time.monotonic())
            ready, _, _ = select.select([client], [], [], timeout)
            if ready:
                chunk = client.recv(1 << 16)
                stamp = time.monotonic()
                pending += chunk
                *lines, pending = pending.split(b"\n")
                received.extend((stamp, line) for line in lines)
        peak_kb = rss_kb(proc.pid)
        if filler is not None:
            filler.terminate()
            filler_out = filler.communicate()[0]
            if args.bus == "udp_multicast":
                filler_sent = [tuple(map(float, line.split())) for line in filler_out.splitlines()]
        proc.send_signal(signal.SIGTERM)
        client.setblocking(True)
        client.settimeout(30)
        tail = pending
        try:
            while chunk := client.recv(1 << 16):
                tail += chunk
        except TimeoutError:
            pass
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sender.close()
        log.close()
        os.close(master)
        os.close(slave)
    summary = next((json.loads(x) for x in tail.split(b"\n") if b'"summary"' in x), {"counts": {}})

    fix_ms: list[float] = []
    alert_ms: list[float] = []
    matched: set[int] = set()
    alerts: list[str] = []  # every alert of the run, warm-up included, at its drive time
    for stamp, line in received:
        event: dict[str, Any] = json.loads(line)
        if event["event"] in ("spoofing_detected", "spoofing_cleared"):
            test = f" ({event['test']})" if event.get("test") else ""
            alerts.append(f"{event['event']}{test} at {stamp - base:.1f} s")
        if not (wall_start <= stamp <= wall_end):
            continue
        k = bisect.bisect_right(writes, stamp) - 1
        if k < writes_start:  # an epoch written before the measured interval
            continue
        if event["event"] == "position" and event.get("source") == "gps" and k not in matched:
            matched.add(k)
            fix_ms.append((stamp - writes[k]) * 1e3)
        elif event["event"] in ("spoofing_detected", "spoofing_cleared"):
            alert_ms.append((stamp - writes[k]) * 1e3)
    measured_epochs = len(writes) - writes_start
    interval = wall_end - wall_start
    return Result(
        bus=args.bus,
        frames_per_s=(
            bus_end - bus_start
            if args.bus == "vcan"
            else i_can - i_can_start + sent_between(filler_sent, wall_start, wall_end)
        )
        / interval,
        can_lag_s=lag_s,
        sent_frames=i_can,
        daemon_frames=int(summary["counts"].get("frames", -1)),
        cpu_percent=100.0 * (sum(cpu_end) - sum(cpu_start)) / CLK_TCK / interval,
        system_cpu_percent=100.0 * (cpu_end[1] - cpu_start[1]) / CLK_TCK / interval,
        fix_latency_ms=fix_ms,
        alert_latency_ms=alert_ms,
        epochs=measured_epochs,
        unmatched_epochs=measured_epochs - len(fix_ms),
        peak_rss_mb=peak_kb / 1024.0,
        loop_s=cpu_loop_s(),
        loadavg=" ".join(Path("/proc/loadavg").read_text().split()[:3]),
        alerts=alerts,
    )


BUS_NOTES = {
    "udp_multicast": "python-can udp_multicast, filters in the daemon's python-can",
    "vcan": "SocketCAN vcan0, kernel filters, filler from cangen",
}


def report(result: Result, args: argparse.Namespace) -> str:
    def stats(values: list[float]) -> str:
        if not values:
            return "none"
        return (
            f"p50 {statistics.median(values):.2f} ms, p99 {percentile(values, 0.99):.2f} ms, "
            f"max {max(values):.2f} ms (n={len(values)})"
        )

    lines = [
        f"bus: {result.bus} ({BUS_NOTES[result.bus]}), "
        f"sent {args.send}, positions {'on' if args.positions else 'off'}",
        f"frames sent: {result.frames_per_s:.0f}/s over the {args.duration_s:g} s measured "
        f"({result.sent_frames} of the drive's in all; the daemon decoded "
        f"{result.daemon_frames}); the drive's CAN fell behind its schedule by at most "
        f"{result.can_lag_s * 1e3:.0f} ms",
        f"daemon CPU: {result.cpu_percent:.2f} % of one core (goal <= {GOAL_CPU_PERCENT:g} %), "
        f"{result.system_cpu_percent:.2f} % of it in the kernel",
        f"fix latency (write to position event): {stats(result.fix_latency_ms)} "
        f"(goal p99 <= {GOAL_P99_MS:g} ms); epochs {result.epochs}, "
        f"without a trusted position {result.unmatched_epochs}",
        f"alert latency (write to spoofing_detected/cleared): {stats(result.alert_latency_ms)}",
        f"alerts in the whole run (jumps from {JUMP_AT_S:g} s every {JUMP_CYCLE_S:g} s): "
        + (", ".join(result.alerts) or "none"),
        f"daemon peak RSS: {result.peak_rss_mb:.1f} MB",
        f"cpu loop: {result.loop_s:.3f} s"
        + (
            f" (host {args.host_loop_s:.3f} s: slowdown x{result.loop_s / args.host_loop_s:.1f})"
            if args.host_loop_s
            else ""
        ),
        f"load average at the end: {result.loadavg}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bus", choices=("udp_multicast", "vcan"), default="udp_multicast")
    parser.add_argument("--frames-per-s", type=float, default=4000.0)
    parser.add_argument(
        "--send",
        choices=("bus", "passing"),
        default="bus",
        help="bus: the drive's frames and filler, --frames-per-s in all; passing: only the speed "
        "and steering frames, what a kernel filter lets through",
    )
    parser.add_argument("--warmup-s", type=float, default=20.0)
    parser.add_argument("--duration-s", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument(
        "--no-positions", dest="positions", action="store_false", help="alerts only, as deployed"
    )
    parser.add_argument(
        "--no-jumps",
        dest="jumps",
        action="store_false",
        help="a clean drive: every fix trusted and timed (a latched alarm stops the timing)",
    )
    parser.add_argument("--start-timeout-s", type=float, default=300.0)
    parser.add_argument("--host-loop-s", type=float, default=None, help="the host's cpu loop")
    parser.add_argument("--loop-only", action="store_true", help="print the cpu loop's seconds")
    parser.add_argument("--prepare", action="store_true", help="simulate the drive, and stop")
    parser.add_argument(
        "--cprofile", type=Path, help="run the daemon under cProfile, its stats to this file"
    )
    parser.add_argument("--filler-process", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.filler_process:
        return filler_process(args.filler_process)
    if args.prepare:
        simulated_drive(drive_s(args), args.seed)
        return 0
    if args.loop_only:
        print(f"{cpu_loop_s():.4f}")
        return 0
    result = run(args)
    print(report(result, args))
    fix = result.fix_latency_ms
    ok = (
        result.cpu_percent <= GOAL_CPU_PERCENT
        and bool(fix)
        and percentile(fix, 0.99) <= GOAL_P99_MS
    )
    print("goals met" if ok else "goals NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
