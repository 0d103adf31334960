"""A simulated drive's files: PREFIX.log (candump -L), PREFIX.nmea and PREFIX.json (the truth).

The JSON records what made the drive (the full command line, seed, profile,
the true car), the attack as it acted, the route's turns and stops, and a
1 Hz truth track (time, lat, lon, speed, course, steering wheel angle).
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from canspoofd import __version__
from canspoofd.model.geo import heading_to_course_deg
from canspoofd.offline.candump import write_candump

if TYPE_CHECKING:
    from canspoofd.sim.simulate import SimulatedDrive


def drive_metadata(
    drive: SimulatedDrive, *, command: Sequence[str], profile_path: str
) -> dict[str, Any]:
    """The content of PREFIX.json."""
    cfg, truth = drive.config, drive.truth
    per_id: dict[str, int] = {}
    for f in drive.frames:
        key = f"0x{f.frame_id:03X}"
        per_id[key] = per_id.get(key, 0) + 1
    attack: dict[str, Any] = {
        "kind": cfg.attack.kind,
        "start_time": None,
        "end_time": None,
        "params": cfg.attack.params() if cfg.attack.kind != "none" else {},
    }
    if drive.attack is not None:
        attack.update(
            start_time=round(cfg.start_time + drive.attack.start_s, 3),
            end_time=round(cfg.start_time + drive.attack.end_s, 3),
            start_offset_s=round(drive.attack.start_s, 3),
        )
        attack["params"].update(
            {
                k: (round(v, 6) if isinstance(v, float) else v)
                for k, v in drive.attack.detail.items()
            }
        )
    seconds = np.arange(0.0, cfg.duration_s + 1e-9, 1.0)
    rows = []
    for t in seconds:
        lat, lon = drive.frame.to_latlon(float(truth.at(t, "x_m")), float(truth.at(t, "y_m")))
        rows.append(
            [
                round(cfg.start_time + float(t), 3),
                round(lat, 7),
                round(lon, 7),
                round(float(truth.at(t, "speed_mps")), 3),
                round(heading_to_course_deg(float(truth.at(t, "heading_rad"))), 2),
                round(math.degrees(float(truth.at(t, "steering_wheel_rad"))), 2),
            ]
        )
    turns = []
    for turn in drive.route.turns:
        hit = np.nonzero(truth.progress_m >= turn.s_start_m)[0]
        if len(hit):
            turns.append(
                {
                    "time": round(cfg.start_time + float(truth.time_s[hit[0]]), 3),
                    "direction": "left" if turn.angle_rad > 0 else "right",
                    "angle_deg": round(math.degrees(turn.angle_rad), 2),
                }
            )
    # The receiver's and logger's options, where set (a drive without them records none).
    receiver: dict[str, Any] = {}
    if cfg.gps_update_hz is not None:
        receiver["update_hz"] = cfg.gps_update_hz
    if cfg.gps_position_only:
        receiver["position_only"] = True
    if cfg.logger_gaps:
        receiver["logger_gaps"] = [
            {"start_time": round(cfg.start_time + g.start_s, 3), "duration_s": g.duration_s}
            for g in cfg.logger_gaps
        ]
    stopped = truth.speed_mps == 0.0
    starts = np.nonzero(stopped[1:] & ~stopped[:-1])[0] + 1
    return {
        "generator": f"canspoofd {__version__} simulate",
        "command": shlex.join(command),
        "seed": cfg.seed,
        "scenario": cfg.scenario,
        "duration_s": cfg.duration_s,
        "start_time": cfg.start_time,
        "origin": {"lat": cfg.origin_lat_deg, "lon": cfg.origin_lon_deg},
        # A path relative to the repository root, as canspoofd.data reads it.
        "profile": profile_path,
        "vehicle": {
            "name": drive.profile.name,
            "wheelbase_m": drive.profile.wheelbase_m,
            "steering_ratio": drive.profile.steering_ratio,
        },
        "true_steering_ratio": drive.true_steering_ratio,
        "true_steering_offset_deg": cfg.true_steering_offset_deg,
        "speed_scale_error": cfg.speed_scale_error,
        "gps_noise_scale": cfg.gps_noise_scale,
        "sensor_noise_scale": cfg.sensor_noise_scale,
        "attack": attack,
        "can": {"interface": cfg.interface, "frames": len(drive.frames), "per_id": per_id},
        "gps": {
            "rate_hz": cfg.gps_rate_hz,
            "epochs": len(drive.gps.time_s),
            "no_fix_epochs": int((~drive.gps.valid).sum()),
            **receiver,
        },
        "route": {
            "length_m": round(float(truth.progress_m[-1]), 1),
            "turns": turns,
            "stops": [round(cfg.start_time + float(truth.time_s[i]), 3) for i in starts],
        },
        "truth": {
            "fields": ["time", "lat", "lon", "speed_mps", "course_deg", "steering_wheel_deg"],
            "rate_hz": 1.0,
            "rows": rows,
        },
    }


def write_drive(
    drive: SimulatedDrive, prefix: str | Path, *, command: Sequence[str], profile_path: str
) -> tuple[Path, Path, Path]:
    """PREFIX.log, PREFIX.nmea and PREFIX.json; ``command`` is recorded as what made them."""
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    log, nmea, meta = (prefix.with_name(prefix.name + ext) for ext in (".log", ".nmea", ".json"))
    write_candump(log, drive.frames, drive.config.interface)
    nmea.write_text("".join(line + "\n" for line in drive.gps.lines))
    metadata = drive_metadata(drive, command=command, profile_path=profile_path)
    meta.write_text(json.dumps(metadata, separators=(",", ":")) + "\n")
    return log, nmea, meta
