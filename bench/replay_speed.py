"""One-core replay speed against what a user would write instead, side by side in one run.

The log is issue 12's: 600 s of the RAV4's bus-0 traffic (its IDs at their rates), the 60 s
comma2k19 drive repeated ten times end to end, and its NMEA repeated with it (times moved on by
the same 60 s, so each seam is a 1 km jump of GPS: one alarm per seam, as a real replay of such a
log would have). Without ../shared/data, a simulated 600 s urban drive of the demo car stands in:
its bus is the simulator's (speed and steering at 50 and 100 Hz, five other IDs, about 60 % of the
frames speed or steering), which the figures then say.

Each figure is CPU seconds (``time.process_time``), best of 3 interleaved runs, in this one
process:

- baseline: python-can's ``CanutilsLogReader`` and cantools decoding the profile's two messages
  (``Database.decode_message``), no estimation: what a user would write to read the signals;
- canspoofd's candump reader alone (``read_candump`` with the profile's decoder refusing the IDs
  it does not take);
- ``canspoofd replay --quiet --events /dev/null``, in-process, under ``consistency`` (the default)
  and ``paper``.

Run: .venv/bin/python bench/replay_speed.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import functools
import math
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RAV4 = REPO.parent / "shared" / "data" / "real" / "comma2k19_rav4_highway"
RAV4_PROFILE = REPO / "dbc" / "toyota_rav4_2018.toml"
DEMO_PROFILE = REPO / "dbc" / "demo.toml"
REPEATS = 10  # 10 x the 60 s drive: issue 12's 600 s log
RUNS = 3


def nmea_checksum(body: str) -> str:
    return f"{functools.reduce(lambda acc, ch: acc ^ ord(ch), body, 0):02X}"


def shifted_sentence(line: str, shift_s: float) -> str:
    """An RMC or GGA line, its time of day moved on by ``shift_s`` (same day), checksum redone."""
    star = line.rfind("*")
    body = line[1:star] if star > 0 else line[1:]
    fields = body.split(",")
    if fields[0][2:] in ("RMC", "GGA") and fields[1]:
        seconds = (
            int(fields[1][:2]) * 3600 + int(fields[1][2:4]) * 60 + float(fields[1][4:]) + shift_s
        )
        hours, rest = divmod(seconds, 3600.0)
        minutes, secs = divmod(rest, 60.0)
        fields[1] = f"{int(hours):02d}{int(minutes):02d}{secs:05.2f}"
    body = ",".join(fields)
    return f"${body}*{nmea_checksum(body)}"


def build_rav4_log(out: Path) -> tuple[Path, Path, Path, str]:
    lines = (RAV4 / "can0.log").read_text().splitlines()
    first = float(lines[0][1 : lines[0].index(")")])
    last = float(lines[-1][1 : lines[-1].index(")")])
    period_s = round(last - first + 0.01, 2)  # the log's span and about one frame interval
    can_log, nmea = out / "rav4_600s.log", out / "rav4_600s.nmea"
    with can_log.open("w") as handle:
        for k in range(REPEATS):
            for line in lines:
                close = line.index(")")
                handle.write(f"({float(line[1:close]) + k * period_s:.6f}{line[close:]}\n")
    sentences = (RAV4 / "gps.nmea").read_text().splitlines()
    with nmea.open("w") as handle:
        for k in range(REPEATS):
            for line in sentences:
                handle.write(shifted_sentence(line, k * period_s) + "\n")
    what = f"the RAV4's 60 s bus-0 log repeated {REPEATS} times ({REPEATS * period_s:.0f} s)"
    return can_log, nmea, RAV4_PROFILE, what


def build_simulated_log(out: Path) -> tuple[Path, Path, Path, str]:
    prefix = out / "urban_600s"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "canspoofd.cli",
            "simulate",
            "--out",
            str(prefix),
            "--scenario",
            "urban",
            "--duration",
            "600",
            "--seed",
            "1",
        ],
        check=True,
    )
    what = (
        "a simulated 600 s urban drive of the demo car (the simulator's bus: ~60 % speed+steering)"
    )
    return prefix.with_suffix(".log"), prefix.with_suffix(".nmea"), DEMO_PROFILE, what


def best_cpu_s(fns: list[Callable[[], object]]) -> list[float]:
    """Each one's best CPU seconds of RUNS, the runs interleaved (a, b, c, a, b, c, ...): a load
    that changes during the bench then moves every figure alike, not one of them."""
    best = [math.inf] * len(fns)
    for _ in range(RUNS):
        for i, fn in enumerate(fns):
            start = time.process_time()
            fn()
            best[i] = min(best[i], time.process_time() - start)
    return best


def baseline(can_log: Path, profile_path: Path) -> Callable[[], int]:
    """python-can's candump reader and cantools decoding the two profile messages."""
    import can
    import cantools

    from canspoofd.model.profile import load_profile

    profile = load_profile(profile_path)
    db = cantools.database.load_file(str(profile.dbc_path), strict=profile.dbc_strict)
    wanted = {
        db.get_message_by_name(profile.speed.message).frame_id,
        db.get_message_by_name(profile.steering.message).frame_id,
    }

    def run() -> int:
        decoded = 0
        with can.CanutilsLogReader(str(can_log)) as reader:
            for msg in reader:
                if msg.arbitration_id in wanted:
                    db.decode_message(msg.arbitration_id, msg.data)
                    decoded += 1
        return decoded

    return run


def candump_reader(can_log: Path, profile_path: Path) -> Callable[[], int]:
    """canspoofd's candump reader alone, the profile's decoder refusing the IDs it does not take
    (what ``replay`` reads the log with, before any decoding)."""
    from canspoofd.core.decode import FrameDecoder
    from canspoofd.model.profile import load_profile
    from canspoofd.sources.logs import read_candump

    decoder = FrameDecoder(load_profile(profile_path))
    return lambda: sum(1 for _ in read_candump(can_log, decoder.knows))


def canspoofd_replay(can_log: Path, nmea: Path, profile: Path, detector: str) -> Callable[[], int]:
    from canspoofd.cli import main

    argv = [
        "replay",
        "--can",
        str(can_log),
        "--gps",
        str(nmea),
        "--profile",
        str(profile),
        "--detector",
        detector,
        "--quiet",
        "--events",
        "/dev/null",
    ]
    return lambda: main(argv)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="build the log in this folder and keep it")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        build = build_rav4_log if (RAV4 / "can0.log").exists() else build_simulated_log
        can_log, nmea, profile, what = build(out)
        with can_log.open() as handle:
            frames = sum(1 for _ in handle)
        print(f"log: {what}: {frames} frames; CPU seconds, best of {RUNS}")
        rows = [
            (
                "baseline: python-can CanutilsLogReader + cantools decode",
                baseline(can_log, profile),
            ),
            ("canspoofd's candump reader alone (no decoding)", candump_reader(can_log, profile)),
        ]
        for detector in ("consistency", "paper"):
            rows.append(
                (
                    f"canspoofd replay --detector {detector}",
                    canspoofd_replay(can_log, nmea, profile, detector),
                )
            )
        names, fns = zip(*rows, strict=True)
        results = list(zip(names, best_cpu_s(list(fns)), strict=True))
    base_s = results[0][1]
    for name, cpu_s in results:
        print(
            f"{name:58s} {cpu_s:7.2f} s  {frames / cpu_s:10,.0f} frames/s  "
            f"{base_s / cpu_s:5.2f}x the baseline's speed"
        )
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of the whole run: {rss_mb:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
