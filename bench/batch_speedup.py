"""`canspoofd batch` on local cores: the same drives with --jobs 1 and --jobs N, wall and CPU time.

Eight copies of a bundled drive (default clean_urban, 150 s, 37,650 frames) in a temporary
folder, each run as a subprocess, best wall time of ``--repeat`` runs, alternating the job counts
so that the load of a shared machine falls on both alike. The CPU seconds are the command's and
its workers' (RUSAGE_CHILDREN). Each run's events files must be identical.
Run: .venv/bin/python bench/batch_speedup.py [--copies 8] [--jobs 2] [--repeat 2] [--drive NAME]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CANSPOOFD = Path(sys.executable).with_name("canspoofd")


def run_batch(drives: Path, out: Path, jobs: int) -> tuple[float, float]:
    """Wall and CPU seconds (the command and its workers) of one batch."""
    shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(
        [
            *(str(CANSPOOFD), "batch", str(drives), "--out", str(out), "--jobs", str(jobs)),
            *("--quiet", "--profile", str(REPO / "dbc" / "demo.toml")),
        ],
        check=True,
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def events(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.jsonl"))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=8)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--drive", default="clean_urban")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        drives = Path(tmp) / "drives"
        drives.mkdir()
        for n in range(args.copies):
            for ext in (".log", ".nmea"):
                shutil.copy(REPO / "vcan_fixtures" / f"{args.drive}{ext}", drives / f"d{n}{ext}")
        frames = args.copies * sum(1 for _ in (drives / "d0.log").open())
        best: dict[int, tuple[float, float]] = {}
        outputs: dict[int, dict[str, bytes]] = {}
        for _ in range(args.repeat):
            for jobs in (1, args.jobs):
                out = Path(tmp) / f"out{jobs}"
                wall, cpu = run_batch(drives, out, jobs)
                if jobs not in best or wall < best[jobs][0]:
                    best[jobs] = (wall, cpu)
                outputs[jobs] = events(out)
        same = outputs[1] == outputs[args.jobs] and len(outputs[1]) == args.copies
        print(
            f"{args.copies} x {args.drive} ({frames:,} frames), {os.cpu_count()} cores, "
            f"load average {os.getloadavg()[0]:.1f}, best of {args.repeat}:"
        )
        for jobs, (wall, cpu) in best.items():
            print(
                f"  --jobs {jobs}: {wall:6.1f} s wall, {cpu:6.1f} s CPU, "
                f"{frames / wall:8,.0f} frames/s"
            )
        speedup = best[1][0] / best[args.jobs][0]
        print(
            f"  speedup --jobs {args.jobs} over --jobs 1: {speedup:.2f}x; events identical: {same}"
        )
        return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
