"""CPU seconds and figures of `canspoofd calibrate` on a real drive: this checkout's learn/ against
an older commit's (the old path), on the same engine, each in a fresh process.

The drive's fixes are moved onto its CAN clock as `--gps-offset auto` does, then cut to its first
``--seconds`` (default: all of it). CPU is the process's user + system time (time.process_time):
the load (decode the log, estimate the offset) and the calibration apart.

Run:
    .venv/bin/python bench/calibrate_speed.py [--drive DIR] [--seconds S] [--old REV]
        [--no-noise]
``--old REV`` also runs learn/calibration.py and learn/noise_estimation.py as they were at REV
(for instance 3dff3ae, before the fast search); that path took 10 min on 600 s of a drive.
``--old-file`` names other modules (under src/canspoofd) to take from REV, instead: for instance
``--old-file offline/replay.py`` for the replay loop every search trial runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
IDF = REPO.parent / "shared" / "data" / "real" / "idf_nl_commute"
OLD_FILES = ("learn/calibration.py", "learn/noise_estimation.py")


def measure(drive_dir: Path, profile_path: Path, seconds: float, noise: bool) -> dict[str, object]:
    """One calibration, in this process: CPU seconds and every figure it gives."""
    from canspoofd.learn.calibration import calibrate
    from canspoofd.model.profile import load_profile
    from canspoofd.offline.gps_offset import estimate_gps_offset
    from canspoofd.offline.replay import load_drive

    start = time.process_time()
    profile = load_profile(profile_path)
    drive = load_drive(profile, drive_dir / "can0.log.gz", drive_dir / "gps.nmea")
    offset = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
    )
    drive = drive.with_gps_offset(offset.offset_s)
    if math.isfinite(seconds):
        first = drive.fixes[0].time
        drive = drive.between(-math.inf, first + seconds)
    loaded = time.process_time()
    result = calibrate(profile, drive, noise=noise)
    done = time.process_time()
    out: dict[str, object] = {
        "cpu_load_s": loaded - start,
        "cpu_calibrate_s": done - loaded,
        "gps_offset_s": offset.offset_s,
        "fixes": len(drive.fixes),
        "steering_ratio": result.steering_ratio,
        "steering_offset_deg": result.steering_offset_deg,
        "speed_scale": result.speed_scale,
        "speed_scale_sigma": result.speed_scale_sigma,
        "regression_coeffs": list(result.regression_coeffs),
        "error_before_m": result.before_kinematic.mean_m,
        "error_after_m": result.after_kinematic.mean_m,
        "error_after_regression_m": (
            result.after_regression.mean_m if result.after_regression else None
        ),
        "sweep_replays": len(result.sweep),
    }
    if result.noise is not None:
        n = result.noise
        out.update(
            noise=n.figures,
            identified=list(n.identified),
            noise_sigma_log=getattr(n, "sigma_log", {}),
            noise_replays=n.evaluations,
            mean_nis=n.at_estimate.mean_nis,
        )
    return out


def old_tree(rev: str, files: tuple[str, ...]) -> Path:
    """This checkout's package with the learn/ modules of ``rev``: the old path on today's
    engine."""
    root = Path(tempfile.mkdtemp(prefix="calibrate_old_"))
    shutil.copytree(REPO / "src" / "canspoofd", root / "canspoofd")
    for name in files:
        text = subprocess.run(
            ["git", "show", f"{rev}:src/canspoofd/{name}"],
            cwd=REPO,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        (root / "canspoofd" / name).write_text(text)
    return root


def run(path: Path | None, args: argparse.Namespace) -> dict[str, object]:
    """``measure`` in a fresh process, on ``path``'s package (None: this checkout's)."""
    env = dict(os.environ)
    if path is not None:
        env["PYTHONPATH"] = str(path)
    cmd = [sys.executable, __file__, "--worker", "--drive", str(args.drive)]
    cmd += ["--profile", str(args.profile), "--seconds", str(args.seconds)]
    cmd += ["--no-noise"] if args.no_noise else []
    done = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    result: dict[str, object] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drive", type=Path, default=IDF / "20210215_072115")
    parser.add_argument("--profile", type=Path, default=IDF / "idf.toml")
    parser.add_argument("--seconds", type=float, default=math.inf)
    parser.add_argument("--old", metavar="REV", help="also run learn/ as it was at REV")
    parser.add_argument(
        "--old-file",
        action="append",
        metavar="MODULE",
        help=f"a module to take from REV (repeatable; default: {' '.join(OLD_FILES)})",
    )
    parser.add_argument("--no-noise", action="store_true")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(measure(args.drive, args.profile, args.seconds, not args.no_noise)))
        return 0
    if not (args.drive / "can0.log.gz").exists():
        print(f"no drive at {args.drive} (the real drives are in ../shared/data)", file=sys.stderr)
        return 2
    results = {"new": run(None, args)}
    if args.old:
        tree = old_tree(args.old, tuple(args.old_file or OLD_FILES))
        try:
            results[f"old ({args.old})"] = run(tree, args)
        finally:
            shutil.rmtree(tree)
    names = list(results)
    keys = [k for k in results["new"] if all(k in r for r in results.values())]
    print(f"{args.drive.name}, first {args.seconds:g} s" + (" (no noise)" if args.no_noise else ""))
    print(f"| figure | {' | '.join(names)} |")
    print(f"|---|{'---|' * len(names)}")
    for key in keys:
        print(f"| {key} | {' | '.join(_cell(results[n][key]) for n in names)} |")
    return 0


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_cell(v)}" for k, v in value.items())
    if isinstance(value, list):
        return ", ".join(_cell(v) for v in value)
    return str(value)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
