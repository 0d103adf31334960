"""The learned calibration's state file: JSON under the service's StateDirectory.

systemd's ``StateDirectory=canspoofd`` creates /var/lib/canspoofd and sets
``STATE_DIRECTORY`` to it; that variable wins over the default. A write is
atomic (a temporary file in the same directory, fsynced, then renamed over the
old one), so a crash leaves the old file or the new one, never half of one.
A missing, corrupt or foreign file (another vehicle's name or DBC, another
schema) is never fatal: load returns None with the reason, logged as a warning.
Whatever the file holds (it survives reboots, and anyone who could write it can
put anything there) loading never raises, and a calibration it returns is
finite and within the learner's bounds around the configured car
(``CalibrationBounds``): a value outside them is refused (``out_of_bounds``),
not clamped, since a clamped one can still sit at a bound the car is not at.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from canspoofd.core.online_calibration import (
    CalibrationBounds,
    LearnedCalibration,
    OnlineCalibrator,
)
from canspoofd.log import get_logger
from canspoofd.model.profile import VehicleProfile

DEFAULT_STATE_DIRECTORY = Path("/var/lib/canspoofd")
STATE_FILE_NAME = "learned_calibration.json"
SCHEMA = 1
# What save_state writes is about 400 bytes; a file much larger is not ours, and is not read whole.
MAX_STATE_BYTES = 64 * 1024

_log = get_logger("state_file")

# Each is counted as state_<status> when load_state is given counts.
StateStatus = Literal[
    "loaded", "missing", "unreadable", "corrupt", "schema", "other_vehicle", "out_of_bounds"
]


@dataclass(frozen=True, slots=True)
class StateLoad:
    calibration: LearnedCalibration | None
    status: StateStatus
    path: Path


def state_directory(directory: str | Path | None = None) -> Path:
    """An explicit directory, else $STATE_DIRECTORY (its first entry), else /var/lib/canspoofd."""
    if directory is not None:
        return Path(directory)
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return DEFAULT_STATE_DIRECTORY


def state_path(directory: str | Path | None = None) -> Path:
    return state_directory(directory) / STATE_FILE_NAME


def _vehicle(profile: VehicleProfile) -> dict[str, str]:
    return {"name": profile.name, "dbc_path": str(profile.dbc_path)}


def save_state(
    calibration: LearnedCalibration, profile: VehicleProfile, directory: str | Path | None = None
) -> Path:
    """Write atomically; raises OSError (the caller logs it and carries on)."""
    from canspoofd import __version__

    path = state_path(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {
        "schema": SCHEMA,
        "version": __version__,
        "vehicle": _vehicle(profile),
        "steering_ratio": calibration.steering_ratio,
        "steering_offset_deg": calibration.steering_offset_deg,
        "speed_scale": calibration.speed_scale,
        "spans_used": calibration.spans_used,
        "updated_time": calibration.updated_time,
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{STATE_FILE_NAME}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as out:
            json.dump(body, out, indent=2, sort_keys=True)
            out.write("\n")
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    try:  # the rename itself made durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
    _log.info(
        "calibration_saved",
        path=str(path),
        steering_ratio=round(calibration.steering_ratio, 3),
        steering_offset_deg=round(calibration.steering_offset_deg, 3),
        speed_scale=round(calibration.speed_scale, 4),
        spans_used=calibration.spans_used,
    )
    return path


def _finite(value: Any) -> float | None:
    """``value`` as a finite float, or None (a non-number, a bool, or beyond a double: 10**400)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _number(body: dict[str, Any], key: str) -> float:
    number = _finite(body[key])
    if number is None:
        raise ValueError(f"{key} is not a finite number: {str(body[key])[:40]!r}")
    return number


def _read_regular(path: Path, limit: int) -> bytes:
    """Up to ``limit`` bytes of a regular file. Opened non-blocking and checked before reading:
    a FIFO there would block the start for good, a device (/dev/zero) would never end."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(f"{path} is not a regular file")
        chunks: list[bytes] = []
        size = 0
        while size < limit and (chunk := os.read(fd, limit - size)):
            chunks.append(chunk)
            size += len(chunk)
        return b"".join(chunks)
    finally:
        os.close(fd)


def load_state(
    profile: VehicleProfile,
    directory: str | Path | None = None,
    *,
    counts: Counter[str] | None = None,
) -> StateLoad:
    """The learned calibration for this vehicle, or None and why (never raises)."""
    path = state_path(directory)

    def fail(status: StateStatus, **detail: Any) -> StateLoad:
        if counts is not None:
            counts[f"state_{status}"] += 1
        if status == "missing":
            _log.info("calibration_state_missing", path=str(path))
        else:
            _log.warning("calibration_state_ignored", path=str(path), reason=status, **detail)
        return StateLoad(None, status, path)

    try:
        raw = _read_regular(path, MAX_STATE_BYTES + 1)
        text = raw.decode()
    except FileNotFoundError:
        return fail("missing")
    except (OSError, UnicodeDecodeError) as exc:
        return fail("unreadable", error=str(exc))
    if len(raw) > MAX_STATE_BYTES:
        return fail("corrupt", error=f"larger than {MAX_STATE_BYTES} bytes")
    try:
        body = json.loads(text)
        if not isinstance(body, dict):
            raise ValueError("not a JSON object")
        if body.get("schema") != SCHEMA:
            return fail("schema", schema=body.get("schema"), expected=SCHEMA)
        if body.get("vehicle") != _vehicle(profile):
            return fail("other_vehicle", found=body.get("vehicle"), expected=_vehicle(profile))
        ratio, offset, scale = (
            _number(body, k) for k in ("steering_ratio", "steering_offset_deg", "speed_scale")
        )
        if not (ratio > 0 and scale > 0):
            raise ValueError("ratio and speed scale must be positive")
        spans = body.get("spans_used", 0)
        calibration = LearnedCalibration(
            ratio,
            offset,
            scale,
            spans if isinstance(spans, int) and not isinstance(spans, bool) and spans > 0 else 0,
            _finite(body.get("updated_time")),
        )
    # json.JSONDecodeError is a ValueError; RecursionError: nesting deeper than the parser's stack.
    except (ValueError, KeyError, TypeError, RecursionError) as exc:
        return fail("corrupt", error=str(exc)[:200])
    bounds = CalibrationBounds.around(profile)
    if outside := bounds.outside(calibration):
        return fail(
            "out_of_bounds",
            values={k: getattr(calibration, k) for k in outside},
            bounds={k: getattr(bounds, k) for k in outside},
        )
    if counts is not None:
        counts["state_loaded"] += 1
    _log.info(
        "calibration_loaded",
        path=str(path),
        steering_ratio=ratio,
        steering_offset_deg=offset,
        speed_scale=scale,
        spans_used=calibration.spans_used,
    )
    return StateLoad(calibration, "loaded", path)


def apply_learned(
    profile: VehicleProfile, calibration: LearnedCalibration | None
) -> VehicleProfile:
    """The profile with the learned ratio, offset and speed scale (unchanged for None).

    ``profile`` must be the configured one: the values are held to the learner's bounds around it
    (load_state has refused a file outside them already; this holds for any other caller)."""
    if calibration is None:
        return profile
    bounded = OnlineCalibrator(profile, prior=calibration).current()
    return replace(
        profile,
        steering_ratio=bounded.steering_ratio,
        steering_offset_deg=bounded.steering_offset_deg,
        speed_scale=bounded.speed_scale,
    )
