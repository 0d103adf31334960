"""The benchmarks' one simulated drive: a ``canspoofd simulate`` urban drive of the demo car, made
once and cached in ``$CANSPOOFD_BENCH_CACHE`` (default /tmp/canspoofd-bench)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "dbc" / "demo.toml"
CANSPOOFD = Path(sys.executable).with_name("canspoofd")
CACHE = Path(os.environ.get("CANSPOOFD_BENCH_CACHE", "/tmp/canspoofd-bench"))


def cached_urban_drive(name: str, duration_s: float, seed: int) -> Path:
    """PREFIX of the cached drive CACHE/NAME (PREFIX.log, PREFIX.nmea), simulated if absent."""
    CACHE.mkdir(parents=True, exist_ok=True)
    prefix = CACHE / name
    if not prefix.with_suffix(".nmea").exists():
        subprocess.run(
            [
                str(CANSPOOFD),
                "simulate",
                "--out",
                str(prefix),
                "--profile",
                str(PROFILE),
                "--scenario",
                "urban",
                "--duration",
                f"{duration_s:g}",
                "--seed",
                str(seed),
            ],
            check=True,
        )
    return prefix
