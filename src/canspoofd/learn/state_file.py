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

Two learners write it. The online learner's figures sit at the top level, with
whether it found them well (``steering_valid``, ``scale_valid``); the
estimator's, each with its 1-sigma, in an optional ``estimator`` section (a file
without either still loads; older readers ignore both). At the next start
(``start_profile``) a figure learned well is applied and marked calibrated, so
the estimator starts from a calibrated profile's tight prior for it; the
estimator's converged figure wins over the online learner's valid one (it was
learned jointly with the receiver's latency and bias, and comes with a sigma
that says how well); the latency starts at the learned value with the learned
sigma, floored at ``MIN_LATENCY_SIGMA_S``. "Converged" is judged against the
configured profile's priors, so that what a run started from does not move the
bar the next run is held to.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

from canspoofd.core.estimator.pipeline import converged
from canspoofd.core.online_calibration import (
    CalibrationBounds,
    LearnedCalibration,
    OnlineCalibrator,
)
from canspoofd.core.repeats import MAX_UPDATE_PERIOD_S
from canspoofd.log import get_logger
from canspoofd.model.events import Figure
from canspoofd.model.profile import CALIBRATED_FIGURES, CalibratedFigure, VehicleProfile

DEFAULT_STATE_DIRECTORY = Path("/var/lib/canspoofd")
STATE_FILE_NAME = "learned_calibration.json"
SCHEMA = 1
# What save_state writes is about 1 kB; a file much larger is not ours, and is not read whole.
MAX_STATE_BYTES = 64 * 1024

# The estimator's figures the file keeps (pipeline.learned() names them so).
EstimatorFigure = Literal["steering_ratio", "steering_offset_deg", "speed_scale", "gps_latency_s"]
ESTIMATOR_FIGURES: tuple[EstimatorFigure, ...] = get_args(EstimatorFigure)
# A learned latency starts the next run with at least this 1-sigma: the receive stamp moves with
# the epoch's length on the wire (20 bytes more or less of a sentence are 21 ms at 9600 baud) and
# with the receiver's load, so a tighter figure says more than the next drive can hold to.
MIN_LATENCY_SIGMA_S = 0.02
# A learned latency more than a navigation period (1 Hz at the slowest) off the configured one is
# the next epoch's fix, not a latency.
LATENCY_BOUND_S = MAX_UPDATE_PERIOD_S

_log = get_logger("state_file")

# Each is counted as state_<status> when load_state is given counts.
StateStatus = Literal[
    "loaded", "missing", "unreadable", "corrupt", "schema", "other_vehicle", "out_of_bounds"
]


@dataclass(frozen=True, slots=True)
class StateLoad:
    """What load_state found: the online learner's figures (None: nothing usable, ``status`` says
    why), whether it had found them well, and the estimator's figures (empty: none saved)."""

    calibration: LearnedCalibration | None
    status: StateStatus
    path: Path
    steering_valid: bool = False
    scale_valid: bool = False
    estimator: Mapping[str, Figure] = field(default_factory=dict)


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


def latency_bounds_s(profile: VehicleProfile) -> tuple[float, float]:
    """The configured latency +- LATENCY_BOUND_S."""
    latency_s = profile.estimator.gps_latency_s
    return (latency_s - LATENCY_BOUND_S, latency_s + LATENCY_BOUND_S)


def _estimator_outside(figures: Mapping[str, Figure], profile: VehicleProfile) -> list[str]:
    """The figures whose value is not finite and within its bounds, or whose sigma is not a
    finite positive number: ratio, offset and scale within CalibrationBounds around ``profile``,
    the latency within latency_bounds_s."""
    bounds = CalibrationBounds.around(profile)
    outside = []
    for name, figure in figures.items():
        low, high = latency_bounds_s(profile) if name == "gps_latency_s" else getattr(bounds, name)
        sigma = figure.sigma
        if not (
            math.isfinite(figure.value)
            and low <= figure.value <= high
            and sigma is not None
            and math.isfinite(sigma)
            and sigma > 0
        ):
            outside.append(name)
    return outside


def merge_estimator(
    saved: Mapping[str, Figure], current: Mapping[str, Figure], profile: VehicleProfile
) -> dict[str, Figure]:
    """What to save of the estimator: this run's figures, except that a converged figure of the
    file is replaced only by a converged one (a filter restarted late in a run, or a run too
    short, must not undo what an earlier one learned). Figures outside the bounds are left out:
    the file would be refused whole at the next start."""
    merged = dict(saved)
    done_before, done_now = converged(saved, profile), converged(current, profile)
    for name, figure in current.items():
        if name in ESTIMATOR_FIGURES and (name in done_now or name not in done_before):
            merged[name] = figure
    for name in _estimator_outside(merged, profile):
        del merged[name]
    return merged


def save_state(
    calibration: LearnedCalibration,
    profile: VehicleProfile,
    directory: str | Path | None = None,
    *,
    steering_valid: bool = False,
    scale_valid: bool = False,
    estimator: Mapping[str, Figure] | None = None,
) -> Path:
    """Write atomically; raises OSError (the caller logs it and carries on).

    ``steering_valid``/``scale_valid``: the online learner found the steering (ratio and offset)
    or the speed scale well; ``estimator``: its figures with their sigmas (those outside the
    bounds are left out, see merge_estimator)."""
    from canspoofd import __version__

    path = state_path(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    figures = merge_estimator({}, estimator or {}, profile)
    body: dict[str, Any] = {
        "schema": SCHEMA,
        "version": __version__,
        "vehicle": _vehicle(profile),
        "steering_ratio": calibration.steering_ratio,
        "steering_offset_deg": calibration.steering_offset_deg,
        "speed_scale": calibration.speed_scale,
        "spans_used": calibration.spans_used,
        "updated_time": calibration.updated_time,
        "steering_valid": steering_valid,
        "scale_valid": scale_valid,
    }
    if figures:
        body["estimator"] = {
            name: {"value": figure.value, "sigma": figure.sigma} for name, figure in figures.items()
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
        steering_valid=steering_valid,
        scale_valid=scale_valid,
        estimator={name: round(figure.value, 4) for name, figure in figures.items()},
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


def _flag(body: dict[str, Any], key: str) -> bool:
    value = body.get(key, False)
    if not isinstance(value, bool):
        raise ValueError(f"{key} is not true or false: {str(value)[:40]!r}")
    return value


def _estimator_figures(body: dict[str, Any]) -> dict[str, Figure]:
    """The ``estimator`` section's figures; a name this version does not know is ignored."""
    section = body.get("estimator", {})
    if not isinstance(section, dict):
        raise ValueError("estimator is not a JSON object")
    figures: dict[str, Figure] = {}
    for name in ESTIMATOR_FIGURES:
        if name not in section:
            continue
        entry = section[name]
        if not isinstance(entry, dict):
            raise ValueError(f"estimator.{name} is not a JSON object")
        figures[name] = Figure(_number(entry, "value"), _number(entry, "sigma"))
    return figures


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
        steering_valid, scale_valid = _flag(body, "steering_valid"), _flag(body, "scale_valid")
        estimator = _estimator_figures(body)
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
    if outside := _estimator_outside(estimator, profile):
        return fail(
            "out_of_bounds",
            estimator={k: (estimator[k].value, estimator[k].sigma) for k in outside},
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
        steering_valid=steering_valid,
        scale_valid=scale_valid,
        estimator={name: (figure.value, figure.sigma) for name, figure in estimator.items()},
    )
    return StateLoad(calibration, "loaded", path, steering_valid, scale_valid, estimator)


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


def learned_well(loaded: StateLoad, profile: VehicleProfile) -> frozenset[CalibratedFigure]:
    """The car's figures the file shows as learned well: valid in the online learner, or converged
    in the estimator (against the configured ``profile``'s priors)."""
    well: set[CalibratedFigure] = set()
    if loaded.calibration is None:
        return frozenset()
    if loaded.steering_valid:
        well |= {"steering_ratio", "steering_offset_deg"}
    if loaded.scale_valid:
        well.add("speed_scale")
    done = converged(loaded.estimator, profile)
    return frozenset(well | {name for name in CALIBRATED_FIGURES if name in done})


def start_profile(profile: VehicleProfile, loaded: StateLoad) -> VehicleProfile:
    """The profile a run starts from: ``profile`` (the configured one) with what the file learned.

    The online learner's figures are applied as ``apply_learned`` does; where the estimator's
    figure converged, its value is applied instead. Each figure learned well (``learned_well``)
    joins ``calibrated``, so the estimator starts from the calibrated prior for it. A converged
    latency starts the estimator at its value, with its sigma floored at MIN_LATENCY_SIGMA_S (or
    at the configured sigma, if that is smaller)."""
    if loaded.calibration is None:
        return profile
    applied = apply_learned(profile, loaded.calibration)
    done = converged(loaded.estimator, profile)

    def value(name: CalibratedFigure, applied_value: float) -> float:
        return loaded.estimator[name].value if name in done else applied_value

    estimator = profile.estimator
    if "gps_latency_s" in done:
        latency = loaded.estimator["gps_latency_s"]
        sigma_s = latency.sigma if latency.sigma is not None else estimator.gps_latency_sigma_s
        estimator = replace(
            estimator,
            gps_latency_s=latency.value,
            gps_latency_sigma_s=min(
                max(sigma_s, MIN_LATENCY_SIGMA_S), estimator.gps_latency_sigma_s
            ),
        )
    return replace(
        applied,
        steering_ratio=value("steering_ratio", applied.steering_ratio),
        steering_offset_deg=value("steering_offset_deg", applied.steering_offset_deg),
        speed_scale=value("speed_scale", applied.speed_scale),
        calibrated=profile.calibrated | learned_well(loaded, profile),
        estimator=estimator,
    )
