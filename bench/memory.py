"""Flat memory: peak RSS of ``canspoofd replay`` on simulated drives of 1 min to 10 h, and of the
daemon on the soak's path, with what the imports alone take.

Each replay runs in a child process and its peak RSS is the kernel's ru_maxrss for that child
(``os.wait4``). Drives are ``canspoofd simulate --scenario urban --seed 3`` (about 250 frames/s,
60 % of them speed or steering), cached in ``$CANSPOOFD_BENCH_CACHE`` (default
/tmp/canspoofd-bench): the 10-hour one is a 415 MB log and takes minutes to simulate.
``--gps-offset auto`` needs three segments of 120 s, so its shortest drive is 10 min. The soak
(``bench/soak.py``, the in-process daemon fed by its real sources) runs as a child too, and its
peak is its own process's (the daemon and the feeder; the simulator and the offline replay are
its children).

    .venv/bin/python bench/memory.py                            # 1 min, 10 min, 1 h, 10 h; soak
    .venv/bin/python bench/memory.py --durations 60,3600 --no-soak
"""

from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _drives import CANSPOOFD, PROFILE, REPO, cached_urban_drive  # bench/ is the script's path

GOAL_MB = 60.0
SHORTEST_AUTO_S = 600.0  # three segments of gps_offset.SEGMENT_S and its search either side

# Cumulative imports, in the order the daemon's start takes them.
IMPORT_STEPS = (
    ("python", ""),
    ("asyncio + ssl", "import asyncio, ssl"),
    ("numpy", "import numpy"),
    ("pyproj", "import pyproj"),
    ("python-can", "import can"),
    ("cantools", "import cantools"),
    ("pynmea2 + structlog", "import pynmea2, structlog"),
    ("canspoofd.live.daemon", "import canspoofd.live.daemon"),
    ("canspoofd.cli", "import canspoofd.cli"),  # what the entry point loads: every subcommand
)


def drive(duration_s: float) -> Path:
    return cached_urban_drive(f"urban_{duration_s:g}", duration_s, 3)


def read_fraction(pid: int, log: Path) -> float | None:
    """How far into ``log`` the process has read (its descriptor's offset), or None."""
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            if os.readlink(fd) == str(log):
                info = Path(f"/proc/{pid}/fdinfo/{fd.name}").read_text()
                return int(info.split()[1]) / log.stat().st_size
    except OSError:
        pass
    return None


def peak_of(
    argv: list[str], log: Path, time_limit_s: float | None
) -> tuple[float, float, int, str]:
    """Peak RSS (MB), CPU seconds and exit status of a child, and its stderr's last line. A child
    still running after ``time_limit_s`` is stopped: its peak so far (VmHWM) is returned, with how
    far into the log it had read as the status."""
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, text=True, cwd=REPO)
        start = time.monotonic()
        while True:
            # wait4, not poll(): poll() would reap the child and lose its rusage.
            pid, status, usage = os.wait4(proc.pid, 0 if time_limit_s is None else os.WNOHANG)
            if pid:
                break
            assert time_limit_s is not None
            if time.monotonic() - start > time_limit_s:
                hwm_kb = next(
                    int(line.split()[1])
                    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                    if line.startswith("VmHWM:")
                )
                fraction = read_fraction(proc.pid, log)
                cpu = sum(int(f) for f in Path(f"/proc/{proc.pid}/stat").read_text().split()[13:15])
                proc.kill()
                proc.wait()
                where = "?" if fraction is None else f"{100 * fraction:.0f} %"
                return hwm_kb / 1024.0, cpu / os.sysconf("SC_CLK_TCK"), -1, f"stopped at {where}"
            time.sleep(1.0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read().strip()
    last = text.splitlines()[-1] if text else ""
    return usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime, proc.returncode, last


def replay_peak(
    duration_s: float, auto: bool, time_limit_s: float | None
) -> tuple[float, float, int, str]:
    prefix = drive(duration_s)
    argv = [
        str(CANSPOOFD),
        "replay",
        "--can",
        str(prefix.with_suffix(".log")),
        "--gps",
        str(prefix.with_suffix(".nmea")),
        "--profile",
        str(PROFILE),
        "--quiet",
        *(["--gps-offset", "auto"] if auto else []),
    ]
    return peak_of(argv, prefix.with_suffix(".log"), time_limit_s)


def estimate_peak(duration_s: float, time_limit_s: float | None) -> tuple[float, float, int, str]:
    """``--gps-offset auto``'s estimate alone (``estimate_gps_offset_from_logs``)."""
    prefix = drive(duration_s)
    code = (
        "import sys\n"
        "from canspoofd.model.profile import load_profile\n"
        "from canspoofd.offline.gps_offset import estimate_gps_offset_from_logs as estimate\n"
        "print(estimate(load_profile(sys.argv[1]), sys.argv[2], sys.argv[3]).offset_s)\n"
    )
    log, nmea = prefix.with_suffix(".log"), prefix.with_suffix(".nmea")
    argv = [sys.executable, "-c", code, str(PROFILE), str(log), str(nmea)]
    return peak_of(argv, log, time_limit_s)


def import_breakdown() -> list[tuple[str, float]]:
    """RSS (MB) after each import step, in one fresh interpreter."""
    code = ["import re, pathlib"]
    code.append(
        "def rss():\n"
        "    text = pathlib.Path('/proc/self/status').read_text()\n"
        "    return int(re.search(r'VmRSS:\\s+(\\d+)', text).group(1)) / 1024\n"
    )
    for name, statement in IMPORT_STEPS:
        if statement:
            code.append(statement)
        code.append(f"print({name!r}, rss(), sep='\\t')")
    out = subprocess.run(
        [sys.executable, "-c", "\n".join(code)], check=True, capture_output=True, text=True
    ).stdout
    return [(line.split("\t")[0], float(line.split("\t")[1])) for line in out.splitlines()]


def soak_peak(hours: float) -> tuple[float, str]:
    """The soak process's own peak RSS (MB, the max of its per-minute samples) and its RSS line.

    Not ru_maxrss: on Linux a child's includes its reaped children's, here the simulator's."""
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "bench" / "soak.py"), "--hours", f"{hours:g}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )
    assert proc.stdout is not None
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    line = next((m.group(0) for m in re.finditer(r"RSS: .*", out)), out.strip()[-300:])
    own = re.search(r"max ([\d.]+) MB", line)
    children = f"ru_maxrss {usage.ru_maxrss / 1024.0:.1f} MB with its children"
    return (
        float(own.group(1)) if own else math.nan
    ), f"{line}; {children} (exit {proc.returncode})"


def count_lines(path: Path) -> int:
    with path.open("rb") as handle:
        return sum(block.count(b"\n") for block in iter(lambda: handle.read(1 << 20), b""))


def label(duration_s: float) -> str:
    return f"{duration_s / 3600:g} h" if duration_s >= 3600 else f"{duration_s / 60:g} min"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", default="60,600,3600,36000", help="seconds, comma-separated")
    parser.add_argument("--soak-hours", type=float, default=0.35, help="one 20-minute trip")
    parser.add_argument("--no-soak", dest="soak", action="store_false")
    parser.add_argument(
        "--offset",
        choices=("both", "none", "auto", "estimate"),
        default="both",
        help="estimate: only --gps-offset auto's estimate, in a child of its own",
    )
    parser.add_argument(
        "--time-limit-s",
        type=float,
        help="stop a replay running longer, and report its peak so far and how far it read",
    )
    parser.add_argument("--no-imports", dest="imports", action="store_false")
    args = parser.parse_args(argv)
    durations = [float(d) for d in args.durations.split(",")]

    if args.imports:
        print("imports (one interpreter, cumulative RSS):")
        before = 0.0
        for name, mb in import_breakdown():
            print(f"  {name:24s} {mb:6.1f} MB  (+{mb - before:.1f})")
            before = mb
        print()
    print(f"{'drive':>8} {'frames':>10} {'gps offset':>10} {'peak RSS':>9} {'CPU':>8}  status")
    peaks: list[float] = []
    stopped = 0
    for duration_s in durations:
        frames = count_lines(drive(duration_s).with_suffix(".log"))
        if args.offset == "estimate":
            mb, cpu_s, rc, last = estimate_peak(duration_s, args.time_limit_s)
            stopped += rc == -1
            peaks.append(mb)
            status = "ok" if rc == 0 else last[:120]
            print(
                f"{label(duration_s):>8} {frames:>10} {'estimate':>10} {mb:7.1f} MB "
                f"{cpu_s:7.1f} s  {status}",
                flush=True,
            )
            continue
        for auto in {"both": (False, True), "none": (False,), "auto": (True,)}[args.offset]:
            if auto and duration_s < SHORTEST_AUTO_S:
                continue
            start = time.monotonic()
            mb, cpu_s, rc, last = replay_peak(duration_s, auto, args.time_limit_s)
            peaks.append(mb)
            stopped += rc == -1
            status = "ok" if rc == 0 else last[:120] if rc == -1 else f"exit {rc}: {last[:120]}"
            print(
                f"{label(duration_s):>8} {frames:>10} {'auto' if auto else 'none':>10} "
                f"{mb:7.1f} MB {cpu_s:7.1f} s  {status} "
                f"({time.monotonic() - start:.0f} s wall)",
                flush=True,
            )
    if args.soak:
        mb, line = soak_peak(args.soak_hours)
        print(f"soak, {args.soak_hours:g} h of driving: peak {mb:.1f} MB; {line}")
        peaks.append(mb)
    spread = max(peaks) - min(peaks)
    verdict = "met" if max(peaks) <= GOAL_MB else "NOT met"
    if stopped:
        verdict = f"not shown ({stopped} replays stopped before the end)"
    print(
        f"\npeaks span {min(peaks):.1f}-{max(peaks):.1f} MB ({spread:.1f} MB); "
        f"goal: flat and <= {GOAL_MB:g} MB: {verdict}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
