"""Harness for the vcan tier's daemon tests (their fixtures are in conftest.py).

The daemon as a real process, a pty GPS, the alert socket and sd_notify readers, and a player
that puts a recorded drive on vcan0 and the pty at its recorded pace.

Only the standard library is imported here, so a host `pytest` (where these tests skip) collects
tests/vcan cheaply; canspoofd itself is imported lazily, inside the tier.

Time. A drive is played on one mapping from log time to wall-clock time. canplayer fixes its own
mapping when it reads its first line (it sends each frame at "now at first line + (frame time -
first frame time)"), so the first CAN segment is started first, and the wall-clock time of its
first frame is taken from the kernel (SO_TIMESTAMP on a raw socket that only listens for that one
frame). The NMEA feeder and any later CAN segment (after a link fault) use that mapping, so GPS
and CAN stay within a few milliseconds of each other, as they were recorded. Live event times are
receive times, i.e. wall clock; `Playback.log_time` turns them back into log time.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "vcan_fixtures"
PROFILE = REPO / "dbc" / "demo.toml"
IFACE = "vcan0"
LOG_IFACE = "vcan0"  # the interface named in the fixtures' candump lines
SO_TIMESTAMP = 29  # Linux: kernel receive time as a struct timeval in ancillary data

# -- figures for the notes: conftest prints them in pytest's summary, so a passing run shows them

FIGURES: list[str] = []


def figure(text: str) -> None:
    FIGURES.append(text)
    print(text, flush=True)


# -- small utilities ------------------------------------------------------------------------------


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True)


def link_exists(iface: str = IFACE) -> bool:
    return subprocess.run(["ip", "link", "show", iface], capture_output=True).returncode == 0


def restore_link(iface: str = IFACE) -> None:
    if not link_exists(iface):
        ip("link", "add", "dev", iface, "type", "vcan")
    ip("link", "set", iface, "up")


def wait_for(
    pred: Callable[[], Any],
    timeout: float,
    what: str,
    *,
    alive: Callable[[], None] | None = None,
    poll: float = 0.05,
) -> Any:
    """Poll ``pred`` until it is truthy (TCG guests are slow: never a fixed sleep)."""
    end = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if alive is not None:
            alive()
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


def sleep_until_wall(t: float) -> None:
    while (left := t - time.time()) > 0:
        time.sleep(min(left, 0.5))


def can_stats() -> dict[str, int]:
    """/proc/net/can/stats as {'TXF': n, 'RXF': n, 'RXMF': n, ...}."""
    stats = {}
    for line in Path("/proc/net/can/stats").read_text().splitlines():
        m = re.match(r"\s*(\d+) .*\((\w+)\)\s*$", line)
        if m:
            stats[m.group(2)] = int(m.group(1))
    return stats


def link_stats(iface: str = IFACE) -> dict[str, dict[str, int]]:
    out = subprocess.run(
        ["ip", "-s", "-j", "link", "show", iface], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out)[0]["stats64"]


# -- drives ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Drive:
    """A vcan_fixtures drive (or a window of one): candump and NMEA lines with their log times."""

    name: str
    meta: dict[str, Any]
    frame_times: list[float]
    frame_lines: list[str]  # candump -L lines, newline included
    sentence_times: list[float]
    sentence_lines: list[str]  # without line end

    @property
    def start(self) -> float:
        return float(self.meta["start_time"])

    @property
    def onset(self) -> float | None:
        attack = self.meta.get("attack") or {}
        return attack.get("start_time") if attack.get("kind") not in (None, "none") else None

    def window(self, lo_s: float, hi_s: float) -> Drive:
        """The drive from lo_s to hi_s seconds after its start (a 'prefix' when lo_s is 0)."""
        lo, hi = self.start + lo_s, self.start + hi_s
        f0, f1 = bisect.bisect_left(self.frame_times, lo), bisect.bisect_left(self.frame_times, hi)
        s0, s1 = (
            bisect.bisect_left(self.sentence_times, lo),
            bisect.bisect_left(self.sentence_times, hi),
        )
        return Drive(
            self.name,
            self.meta,
            self.frame_times[f0:f1],
            self.frame_lines[f0:f1],
            self.sentence_times[s0:s1],
            self.sentence_lines[s0:s1],
        )

    def frames_between(self, lo: float, hi: float) -> tuple[list[float], list[str]]:
        """Frames with lo <= log time < hi (absolute log times)."""
        a, b = bisect.bisect_left(self.frame_times, lo), bisect.bisect_left(self.frame_times, hi)
        return self.frame_times[a:b], self.frame_lines[a:b]

    def write_log(self, path: Path) -> Path:
        path.write_text("".join(self.frame_lines))
        return path


def frame_id(line: str) -> int:
    return int(line.split()[2].split("#", 1)[0], 16)


@functools.cache
def load_drive(name: str) -> Drive:
    from canspoofd.sources.logs import read_nmea_file  # the NMEA times as the project reads them

    meta = json.loads((FIXTURES / f"{name}.json").read_text())
    times, lines = [], []
    with (FIXTURES / f"{name}.log").open() as handle:
        for line in handle:
            if line.startswith("("):
                times.append(float(line[1 : line.index(")")]))
                lines.append(line)
    records = list(read_nmea_file(FIXTURES / f"{name}.nmea"))  # a stream: read it once
    return Drive(name, meta, times, lines, [r.time for r in records], [r.line for r in records])


@functools.cache
def decoded_ids() -> dict[str, int]:
    """{'speed': id, 'steering': id}: the IDs the daemon sets kernel filters for (demo profile)."""
    from canspoofd.core.decode import load_dbc
    from canspoofd.model.profile import load_profile

    profile = load_profile(PROFILE)
    db = load_dbc(profile.dbc_path, strict=profile.dbc_strict)
    return {
        kind: db.get_message_by_name(spec.message).frame_id
        for kind, spec in (("speed", profile.speed), ("steering", profile.steering))
    }


# -- the GPS: a pty behind a symlink --------------------------------------------------------------


class PtyGps:
    """A GPS "serial port": a pty whose slave the daemon opens through a symlink.

    ``swap()`` is an unplug and re-plug: the symlink is pointed at a fresh pty and the old master
    closed, so the daemon's read fails (EIO) and it must re-open the path to carry on.
    """

    def __init__(self, link: Path) -> None:
        self.link = link
        self._lock = threading.Lock()
        self.master, self.slave = self._new_pty()
        self._point_link()
        self.swaps = 0
        self.write_failures = 0

    @staticmethod
    def _new_pty() -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo back into the master before the daemon configures the port
        os.set_blocking(master, False)  # a daemon that stopped reading must not hang the feeder
        return master, slave

    def _point_link(self) -> None:
        tmp = self.link.with_name(self.link.name + ".new")
        if tmp.is_symlink():
            tmp.unlink()
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link)  # atomic: the daemon never sees the path missing

    def write(self, data: bytes, *, patience_s: float = 1.0) -> bool:
        """The whole line or nothing counted as sent: a short write would tear the sentence."""
        with self._lock:
            view = memoryview(data)
            deadline = time.monotonic() + patience_s
            while view:
                try:
                    view = view[os.write(self.master, view) :]
                except (
                    BlockingIOError
                ):  # the daemon is behind (a TCG guest stalls): give it a moment
                    if time.monotonic() > deadline:
                        self.write_failures += 1
                        return False
                    time.sleep(0.005)
                except OSError:  # EIO: the slave side is gone (mid-swap)
                    self.write_failures += 1
                    return False
            return True

    def swap(self) -> None:
        master, slave = self._new_pty()
        with self._lock:
            old_master, old_slave = self.master, self.slave
            self.master, self.slave = master, slave
            self._point_link()
            os.close(old_master)  # the hang-up the daemon sees
            os.close(old_slave)
            self.swaps += 1

    def close(self) -> None:
        with self._lock:
            for fd in (self.master, self.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)


# -- readers --------------------------------------------------------------------------------------


class LineLog:
    """JSON lines read by a thread from a stream; non-JSON lines kept as {'raw': ...}."""

    def __init__(self, stream, name: str) -> None:
        self.items: list[dict[str, Any]] = []
        self._stream = stream
        self.thread = threading.Thread(target=self._read, daemon=True, name=name)
        self.thread.start()

    def _read(self) -> None:
        for line in self._stream:
            if isinstance(line, bytes):
                line = line.decode(errors="replace")
            line = line.strip()
            if not line:
                continue
            try:
                item = json.loads(line)
            except ValueError:
                item = {"raw": line}
            item.setdefault("_wall", time.time())  # when we read it (not part of the event)
            self.items.append(item)

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        items = list(self.items)
        return items if kind is None else [e for e in items if e.get("event") == kind]


class AlertClient(LineLog):
    """A client of the daemon's alert socket (every event it publishes, as JSON lines)."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(str(path))
        super().__init__(self.sock.makefile("rb"), "alert socket reader")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


STATUS_RE = re.compile(r"(\d+) fixes, (\d+) frames, can (\w+), gps port (\w+)")


@dataclass(frozen=True)
class Status:
    wall: float
    text: str
    fixes: int
    frames: int
    can: str
    gps_port: str


class NotifySocket:
    """The service manager's side of sd_notify: a datagram socket that records every message."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.messages: list[tuple[float, str]] = []
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self._closed = False
        self.thread = threading.Thread(target=self._read, daemon=True, name="notify reader")
        self.thread.start()

    def _read(self) -> None:
        while not self._closed:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.time(), data.decode(errors="replace")))

    def seen(self, field_: str) -> bool:
        return any(field_ in text.split("\n") for _, text in list(self.messages))

    def statuses(self) -> list[Status]:
        out = []
        for wall, text in list(self.messages):
            for part in text.split("\n"):
                if part.startswith("STATUS=") and (m := STATUS_RE.search(part)):
                    out.append(
                        Status(
                            wall, part[7:], int(m.group(1)), int(m.group(2)), m.group(3), m.group(4)
                        )
                    )
        return out

    def last_status(self) -> Status | None:
        statuses = self.statuses()
        return statuses[-1] if statuses else None

    def close(self) -> None:
        self._closed = True
        self.thread.join(1.0)
        self.sock.close()


# -- the daemon -----------------------------------------------------------------------------------


@dataclass
class Stopped:
    returncode: int
    summary: dict[str, Any]  # the summary event from the alert socket
    counts: dict[str, int]
    stop_s: float  # SIGTERM to exit


class DaemonProcess:
    """`python -m canspoofd --iface vcan0 --gps LINK ...` as a separate process."""

    def __init__(
        self, workdir: Path, gps: PtyGps, args: list[str], *, watchdog_usec: int | None
    ) -> None:
        self.workdir = workdir
        self.gps = gps
        self.alert_path = workdir / "alerts.sock"
        self.notify = NotifySocket(workdir / "notify.sock")
        self.stderr_path = workdir / "daemon.stderr"
        env = {**os.environ, "NOTIFY_SOCKET": str(self.notify.path), "PYTHONUNBUFFERED": "1"}
        env.pop("WATCHDOG_PID", None)
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        else:
            env.pop("WATCHDOG_USEC", None)
        self.argv = [
            sys.executable,
            "-m",
            "canspoofd",
            "--iface",
            IFACE,
            "--gps",
            str(gps.link),
            "--profile",
            str(PROFILE),
            "--alert-socket",
            str(self.alert_path),
            *args,
        ]
        self.started_monotonic = time.monotonic()
        self._stderr = self.stderr_path.open("wb")
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=self._stderr, env=env, start_new_session=True
        )
        self.stdout = LineLog(self.proc.stdout, "daemon stdout reader")
        self.alerts: AlertClient | None = None
        self.ready_s: float | None = None

    def stderr_tail(self, n: int = 3000) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def check_alive(self) -> None:
        rc = self.proc.poll()
        if rc is not None:
            raise AssertionError(
                f"daemon exited with status {rc}; stderr: {self.stderr_tail()!r}; "
                f"last stdout: {self.stdout.items[-5:]!r}"
            )

    def wait_ready(self, timeout: float = 180.0) -> None:
        wait_for(
            lambda: self.notify.seen("READY=1"),
            timeout,
            "READY=1 from the daemon",
            alive=self.check_alive,
        )
        self.ready_s = time.monotonic() - self.started_monotonic
        self.alerts = AlertClient(self.alert_path)
        wait_for(
            lambda: self.alerts.events("started"),
            30,
            "the started event on the alert socket",
            alive=self.check_alive,
        )

    def logs(self, kind: str) -> list[dict[str, Any]]:
        return self.stdout.events(kind)

    def wait_log(self, kind: str, count: int = 1, timeout: float = 30.0) -> dict[str, Any]:
        wait_for(
            lambda: len(self.logs(kind)) >= count,
            timeout,
            f"{count}x {kind!r} in the daemon's log",
            alive=self.check_alive,
        )
        return self.logs(kind)[count - 1]

    def wait_status(self, pred: Callable[[Status], bool], timeout: float, what: str) -> Status:
        def found():
            return next((s for s in self.notify.statuses() if pred(s)), None)

        return wait_for(found, timeout, what, alive=self.check_alive)

    def stop(self, timeout: float = 90.0) -> Stopped:
        """SIGTERM, then the exit status, the STOPPING=1 notification and the summary event."""
        self.check_alive()
        t = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout)
        stop_s = time.monotonic() - t
        self.stdout.thread.join(10)
        assert self.alerts is not None
        self.alerts.thread.join(10)  # the daemon closes the socket: EOF ends the reader
        summaries = self.alerts.events("summary")
        summary = summaries[-1] if summaries else {}
        return Stopped(rc, summary, dict(summary.get("counts", {})), stop_s)

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        if self.alerts is not None:
            self.alerts.close()
        self.notify.close()
        self._stderr.close()


# -- playback: CAN through canplayer, NMEA through the pty, on one clock ---------------------------


class CanSegment:
    """One canplayer process playing some of a drive's lines from stdin at their recorded pace."""

    def __init__(
        self,
        lines: list[str],
        ids: Counter[int],
        *,
        ignore_timestamps: bool = False,
        iface: str = IFACE,
    ) -> None:
        self.lines = lines
        self.ids = ids
        argv = ["canplayer", *(["-t"] if ignore_timestamps else []), f"{iface}={LOG_IFACE}"]
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        self.writer: threading.Thread | None = None

    def feed_at(self, wall: float) -> None:
        """Write the lines into canplayer's stdin from ``wall`` on (it syncs on the first one)."""

        def write() -> None:
            sleep_until_wall(wall)
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write("".join(self.lines).encode())
                self.proc.stdin.close()
            except (BrokenPipeError, OSError, ValueError):
                pass  # canplayer died; wait() reports it

        self.writer = threading.Thread(target=write, daemon=True, name="canplayer feeder")
        self.writer.start()

    def wait(self, timeout: float) -> int:
        rc = self.proc.wait(timeout)
        if self.writer is not None:
            self.writer.join(5)
        return rc

    def stderr(self) -> str:
        return self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def first_frame_stamp(
    lines: list[str], segment_start: Callable[[], CanSegment], timeout: float = 30.0
) -> tuple[CanSegment, float]:
    """Start a segment and return it with the kernel's receive time of its first frame."""
    can_id = frame_id(lines[0])
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        mask = 0x1FFFFFFF if can_id > 0x7FF else 0x7FF
        flag = 0x80000000 if can_id > 0x7FF else 0
        sock.setsockopt(
            socket.SOL_CAN_RAW,
            socket.CAN_RAW_FILTER,
            struct.pack("=II", can_id | flag, mask | flag),
        )
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)
        sock.bind((IFACE,))
        sock.settimeout(timeout)
        segment = segment_start()
        _, ancillary, _, _ = sock.recvmsg(16, 256)
        for level, kind, data in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP:
                sec, usec = struct.unpack("qq", data[:16])
                return segment, sec + usec / 1e6
        return segment, time.time()
    finally:
        sock.close()


class Playback:
    """A drive put on vcan0 (canplayer) and the pty GPS (a thread) at its recorded pace.

    ``start(until=...)`` plays CAN up to ``until`` (log time) and all of the NMEA; after a link
    fault, ``play_can(lo, hi)`` resumes CAN on the same clock. Frames of a fault's duration are
    simply never sent, as on a real bus.
    """

    def __init__(self, drive: Drive, gps: PtyGps) -> None:
        self.drive = drive
        self.gps = gps
        self.base_log: float | None = None
        self.base_wall: float | None = None
        self.latency_s = (
            0.0  # from writing canplayer's first line to the kernel's stamp on its frame
        )
        self.segments: list[CanSegment] = []
        self.sent = Counter()  # frames handed to canplayer, by ID
        self.epochs_written = 0
        self.epochs_failed = 0
        self._stop = threading.Event()
        self._feeder: threading.Thread | None = None

    # clock
    def wall(self, log_t: float) -> float:
        assert self.base_wall is not None and self.base_log is not None
        return self.base_wall + (log_t - self.base_log)

    def log_time(self, wall_t: float) -> float:
        assert self.base_wall is not None and self.base_log is not None
        return self.base_log + (wall_t - self.base_wall)

    def sleep_until(self, log_t: float) -> None:
        sleep_until_wall(self.wall(log_t))

    # CAN
    def _segment(self, lo: float, hi: float) -> tuple[list[float], list[str], Counter[int]]:
        times, lines = self.drive.frames_between(lo, hi)
        assert lines, f"no frames in [{lo}, {hi})"
        return times, lines, Counter(frame_id(line) for line in lines)

    def start(self, until: float | None = None) -> None:
        times, lines, ids = self._segment(self.drive.frame_times[0], until or float("inf"))
        fed = {}

        def begin() -> CanSegment:
            seg = CanSegment(lines, ids)
            time.sleep(0.5)  # let canplayer start and block on stdin: then it syncs on our write
            fed["wall"] = time.time()
            seg.feed_at(fed["wall"])
            return seg

        seg, stamp = first_frame_stamp(lines, begin)
        self.base_log, self.base_wall = times[0], stamp
        self.latency_s = max(0.0, stamp - fed["wall"])
        self.segments.append(seg)
        self.sent.update(ids)
        self._feeder = threading.Thread(target=self._feed_nmea, daemon=True, name="nmea feeder")
        self._feeder.start()

    def play_can(self, lo: float, hi: float | None = None) -> CanSegment:
        times, lines, ids = self._segment(lo, hi or float("inf"))
        seg = CanSegment(lines, ids)
        seg.feed_at(self.wall(times[0]) - self.latency_s)
        self.segments.append(seg)
        self.sent.update(ids)
        return seg

    def wait_can(self, timeout: float) -> None:
        """Wait for the current CAN segment to finish, and check canplayer sent it all."""
        seg = self.segments[-1]
        rc = seg.wait(timeout)
        assert rc == 0, f"canplayer exited {rc}: {seg.stderr()!r}"

    # NMEA
    def _feed_nmea(self) -> None:
        times, lines = self.drive.sentence_times, self.drive.sentence_lines
        i = 0
        while i < len(lines) and not self._stop.is_set():
            j = i
            while j < len(lines) and times[j] == times[i]:
                j += 1  # one epoch (RMC+GGA share a time): one write, as a receiver sends it
            due = self.wall(times[i])
            while (left := due - time.time()) > 0:
                if self._stop.wait(min(left, 0.5)):
                    return
            data = "".join(line + "\r\n" for line in lines[i:j]).encode()
            if self.gps.write(data):
                self.epochs_written += 1
            else:
                self.epochs_failed += 1
            i = j

    def wait_done(self, timeout: float) -> None:
        self.wait_can(timeout)
        if self._feeder is not None:
            self._feeder.join(timeout)
            assert not self._feeder.is_alive(), "NMEA feeder did not finish"

    def stop(self) -> None:
        self._stop.set()
        for seg in self.segments:
            seg.kill()
        if self._feeder is not None:
            self._feeder.join(5)
