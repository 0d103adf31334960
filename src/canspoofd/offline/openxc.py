"""OpenXC traces to a candump log and an NMEA file, so they replay through the CAN path.

An OpenXC vehicle interface publishes decoded measurements, one JSON object a
line, prefixed by the UNIX time it was logged:

    1332794184.502802: {"name":"steering_wheel_angle","value":-346.985229}

(openxc.org, "OpenXC message format"). The GPS-spoofing paper used exactly
this kind of data from a Ford. We re-encode ``vehicle_speed`` (km/h) and
``steering_wheel_angle`` (degrees, raw sign kept: positive = clockwise on
Ford) into the profile's two messages at their measured times, and pair
``latitude``/``longitude`` lines into RMC+GGA epochs. The trace has no speed
or course over ground from the receiver: speed comes from the nearest
``vehicle_speed``, course from the bearing between successive fixes.
"""

from __future__ import annotations

import bisect
import json
import math
import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pyproj import Geod

from canspoofd.core.decode import encode_speed_and_steering, load_dbc
from canspoofd.core.nmea import format_fix
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.candump import CanFrame, candump_line

_LINE = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*:\s*(\{.*\})\s*$")
_WGS84 = Geod(ellps="WGS84")
# A latitude and its longitude are logged within a few ms; further apart they are not one fix.
PAIR_WINDOW_S = 0.5
# Below this step between fixes the bearing is noise (the trace's 1e-6 deg is 0.1 m): keep the
# course.
COURSE_MIN_STEP_M = 1.0
SPEED_NAME, STEERING_NAME = "vehicle_speed", "steering_wheel_angle"
POSITION_NAMES = ("latitude", "longitude")


@dataclass(frozen=True, slots=True)
class Measurement:
    time: float
    value: float


@dataclass(frozen=True, slots=True)
class TraceFix:
    time: float
    lat_deg: float
    lon_deg: float


@dataclass(frozen=True)
class OpenXcTrace:
    speed_kph: tuple[Measurement, ...]
    steering_deg: tuple[Measurement, ...]
    fixes: tuple[TraceFix, ...]
    malformed: int = 0
    # Why lines were rejected ('not a trace line', 'bad JSON', ...), and the first few line numbers.
    malformed_reasons: Counter[str] = field(default_factory=Counter)
    malformed_examples: tuple[int, ...] = ()
    # Other measurements (engine_speed, ...): well-formed, not needed here.
    ignored: Counter[str] = field(default_factory=Counter)
    unpaired_positions: int = 0


def read_trace(path: str | Path) -> OpenXcTrace:
    with Path(path).open("r", errors="replace") as handle:
        return parse_trace(handle)


def parse_trace(lines: Iterable[str]) -> OpenXcTrace:
    """Every line is either used, ignored by name, or counted as malformed: never fatal."""
    speed: list[Measurement] = []
    steering: list[Measurement] = []
    positions: list[tuple[float, str, float]] = []
    reasons: Counter[str] = Counter()
    examples: list[int] = []
    ignored: Counter[str] = Counter()

    def bad(line_no: int, reason: str) -> None:
        reasons[reason] += 1
        if len(examples) < 5:
            examples.append(line_no)

    for line_no, line in enumerate(lines, 1):
        if not line.strip():
            continue
        match = _LINE.match(line)
        if match is None:
            bad(line_no, "not a trace line")
            continue
        time = float(match.group(1))
        try:
            record = json.loads(match.group(2))
        except ValueError:
            bad(line_no, "bad JSON")
            continue
        if (
            not isinstance(record, dict)
            or not isinstance(record.get("name"), str)
            or "value" not in record
        ):
            bad(line_no, "no name or value")
            continue
        name, value = record["name"], record["value"]
        if name not in (SPEED_NAME, STEERING_NAME, *POSITION_NAMES):
            ignored[name] += 1
            continue
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            bad(line_no, f"{name} is not a number")
            continue
        value = float(value)
        if name == SPEED_NAME:
            if value < 0.0:
                bad(line_no, "negative vehicle_speed")
                continue
            speed.append(Measurement(time, value))
        elif name == STEERING_NAME:
            steering.append(Measurement(time, value))
        else:
            limit = 90.0 if name == "latitude" else 180.0
            if (
                not -limit <= value <= limit or value == 0.0
            ):  # 0.0 is what an interface without fix sends
                bad(line_no, f"{name} out of range")
                continue
            positions.append((time, name, value))
    fixes, unpaired = _pair_positions(positions)
    return OpenXcTrace(
        tuple(sorted(speed, key=lambda m: m.time)),
        tuple(sorted(steering, key=lambda m: m.time)),
        tuple(fixes),
        sum(reasons.values()),
        reasons,
        tuple(examples),
        ignored,
        unpaired,
    )


def _pair_positions(positions: list[tuple[float, str, float]]) -> tuple[list[TraceFix], int]:
    """Latitude and longitude arrive as separate lines: pair each with the other's next line."""
    fixes: list[TraceFix] = []
    unpaired = 0
    pending: tuple[float, str, float] | None = None
    for item in sorted(positions, key=lambda p: p[0]):
        if pending is not None and pending[1] != item[1] and item[0] - pending[0] <= PAIR_WINDOW_S:
            lat = pending[2] if pending[1] == "latitude" else item[2]
            lon = item[2] if pending[1] == "latitude" else pending[2]
            fixes.append(TraceFix(pending[0], lat, lon))
            pending = None
            continue
        if pending is not None:
            unpaired += 1
        pending = item
    return fixes, unpaired + (pending is not None)


@dataclass(frozen=True, slots=True)
class EncodedDrive:
    can_lines: tuple[str, ...]
    nmea_lines: tuple[str, ...]
    speed_frames: int
    steering_frames: int
    epochs: int
    duplicate_epochs: int  # fixes falling on an already used centisecond (NMEA time resolution)


def _nearest(samples: tuple[Measurement, ...], times: list[float], t: float) -> float | None:
    if not samples:
        return None
    i = bisect.bisect_left(times, t)
    candidates = [j for j in (i - 1, i) if 0 <= j < len(samples)]
    best = min(candidates, key=lambda j: abs(times[j] - t))
    return samples[best].value


def encode(
    trace: OpenXcTrace, profile: VehicleProfile, *, interface: str = "vcan0"
) -> EncodedDrive:
    db = load_dbc(profile.dbc_path, strict=profile.dbc_strict)
    speed_msg = db.get_message_by_name(profile.speed.message)
    steer_msg = db.get_message_by_name(profile.steering.message)
    speed_names = {s.name for s in speed_msg.signals}
    steer_names = {s.name for s in steer_msg.signals}
    frames: list[CanFrame] = []

    def add(time: float, frame_id: int, data: bytes) -> None:
        frames.append(CanFrame(round(time * 1e6), frame_id, data))

    for i, m in enumerate(trace.speed_kph):
        extra: dict[str, float] = {
            k: v for k, v in (("COUNTER", i % 16), ("SPEED_VALID", 1)) if k in speed_names
        }
        frame_id, data = encode_speed_and_steering(
            db, profile, speed_mps=_kph_to_mps(m.value), extra=extra
        )
        add(m.time, frame_id, data)
    previous: Measurement | None = None
    for i, m in enumerate(trace.steering_deg):
        extra = {"COUNTER": i % 16} if "COUNTER" in steer_names else {}
        if "STEER_RATE" in steer_names and previous is not None and m.time > previous.time:
            extra["STEER_RATE"] = round((m.value - previous.value) / (m.time - previous.time))
        # The trace's sign is the car's, which the profile's `positive` describes; the frame
        # then carries the raw reading (positive right on Ford), as the real car's bus would.
        sign = 1.0 if profile.steering.positive == "left" else -1.0
        wheel_rad = sign * math.radians(m.value)
        frame_id, data = encode_speed_and_steering(
            db, profile, steering_wheel_rad=wheel_rad, extra=extra
        )
        add(m.time, frame_id, data)
        previous = m
    frames.sort(key=lambda f: f.time_us)  # stable: frames of one microsecond keep their order

    speed_times = [m.time for m in trace.speed_kph]
    nmea: list[str] = []
    used: set[int] = set()
    duplicates = 0
    course = 0.0
    fixes = trace.fixes
    for i, fix in enumerate(fixes):
        centis = round(fix.time * 100.0)
        if centis in used:
            duplicates += 1
            continue
        used.add(centis)
        # Course: the bearing from the previous fix (from this one to the next for the first).
        a, b = (fixes[i - 1], fix) if i > 0 else (fix, fixes[i + 1] if len(fixes) > 1 else fix)
        azimuth, _, step_m = _WGS84.inv(a.lon_deg, a.lat_deg, b.lon_deg, b.lat_deg)
        if step_m >= COURSE_MIN_STEP_M:
            course = azimuth % 360.0
        kph = _nearest(trace.speed_kph, speed_times, fix.time)
        nmea.extend(
            format_fix(
                centis / 100.0,
                fix.lat_deg,
                fix.lon_deg,
                speed_mps=_kph_to_mps(kph or 0.0),
                course_deg=course,
            )
        )
    return EncodedDrive(
        tuple(candump_line(frame, interface) for frame in frames),
        tuple(nmea),
        len(trace.speed_kph),
        len(trace.steering_deg),
        len(used),
        duplicates,
    )


def _kph_to_mps(kph: float) -> float:
    return kph / 3.6


def write_encoded(drive: EncodedDrive, prefix: str | Path) -> tuple[Path, Path]:
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    log, nmea = prefix.with_name(prefix.name + ".log"), prefix.with_name(prefix.name + ".nmea")
    log.write_text("".join(line + "\n" for line in drive.can_lines))
    nmea.write_text("".join(line + "\n" for line in drive.nmea_lines))
    return log, nmea
