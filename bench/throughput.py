"""Replay throughput and memory: how many candump frames per second the full pipeline takes.

Figures are ratios within one run (this machine is noisy): the full replay
(parse + DBC decode + integrate or filter + test), per method and detector, against
parsing the log alone.
Run: make bench   (or .venv/bin/python bench/throughput.py [CAN_LOG NMEA PROFILE])
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import DETECTORS, METHODS, Engine
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import replay
from canspoofd.sources.logs import read_can_log

REPO = Path(__file__).resolve().parents[1]
RAV4 = REPO.parent / "shared" / "data" / "real" / "comma2k19_rav4_highway"


def best_of(n: int, fn) -> float:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv: list[str]) -> int:
    if len(argv) == 3:
        can_log, nmea, profile_path = (Path(a) for a in argv)
    elif (RAV4 / "can0.log").exists():
        can_log, nmea, profile_path = (
            RAV4 / "can0.log",
            RAV4 / "gps.nmea",
            REPO / "dbc" / "toyota_rav4_2018.toml",
        )
    else:
        can_log, nmea = (
            REPO / "vcan_fixtures" / "clean_urban.log",
            REPO / "vcan_fixtures" / "clean_urban.nmea",
        )
        profile_path = REPO / "dbc" / "demo.toml"
    profile = load_profile(profile_path)
    frames = sum(1 for _ in read_can_log(can_log))

    def parse_only() -> None:
        for _ in read_can_log(can_log):
            pass

    def full(method: str, detector: str) -> None:
        engine = Engine(
            profile=profile, decoder=FrameDecoder(profile), method=method, detector_name=detector
        )
        for _ in replay(engine, can_log, nmea):
            pass

    t_parse = best_of(3, parse_only)
    print(f"log: {can_log} ({frames} frames)")
    print(f"parse only:            {frames / t_parse:10.0f} frames/s")
    for detector in DETECTORS:
        for method in METHODS:
            t_full = best_of(3, lambda m=method, d=detector: full(m, d))
            print(
                f"full replay, {method:10s} {detector:11s} {frames / t_full:10.0f} frames/s  "
                f"({t_full / t_parse:.2f}x the parse time)"
            )
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS:              {rss_mb:10.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
