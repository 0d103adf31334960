"""What flows out of the core: one event schema for stdout, the socket and files.

Each event serialises to one JSON object with an ``event`` key naming its kind.
``time`` is always the time of the evidence in UNIX seconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar


@dataclass(frozen=True, slots=True)
class LatLon:
    lat: float
    lon: float


@dataclass(frozen=True, slots=True)
class Event:
    kind: ClassVar[str] = "event"
    time: float

    def to_dict(self) -> dict[str, Any]:
        body = asdict(self)
        return {"event": self.kind, **_rounded(body)}

    def to_json(self) -> str:
        # Strict JSON: a non-finite number (which no input should ever produce) is null, never NaN.
        return json.dumps(self.to_dict(), separators=(",", ":"), sort_keys=False, allow_nan=False)


@dataclass(frozen=True, slots=True)
class Started(Event):
    kind: ClassVar[str] = "started"
    vehicle: str = ""
    method: str = ""
    detector: str = ""
    mode: str = ""  # live | replay
    version: str = ""


@dataclass(frozen=True, slots=True)
class SpoofingDetected(Event):
    kind: ClassVar[str] = "spoofing_detected"
    gps: LatLon = LatLon(0.0, 0.0)
    reconstructed: LatLon = LatLon(0.0, 0.0)
    distance_m: float = 0.0
    method: str = ""
    detector: str = ""
    test: str = (
        ""  # which test fired: "distance" (paper), or a consistency test ("course", "horizon", ...)
    )
    statistic: float = 0.0  # its value: metres for the paper's distance, a NIS for consistency
    gate: float = 0.0  # what it crossed: the threshold, or the chi-square quantile


@dataclass(frozen=True, slots=True)
class SpoofingCleared(Event):
    kind: ClassVar[str] = "spoofing_cleared"
    gps: LatLon = LatLon(0.0, 0.0)
    reconstructed: LatLon = LatLon(0.0, 0.0)
    distance_m: float = 0.0
    method: str = ""
    detector: str = ""


@dataclass(frozen=True, slots=True)
class GpsLost(Event):
    kind: ClassVar[str] = "gps_lost"
    last_fix_time: float = 0.0


@dataclass(frozen=True, slots=True)
class GpsRestored(Event):
    kind: ClassVar[str] = "gps_restored"
    outage_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Position(Event):
    kind: ClassVar[str] = "position"
    lat: float = 0.0
    lon: float = 0.0
    source: str = "gps"  # gps | reconstructed
    speed_mps: float | None = None
    course_deg: float | None = None  # clockwise from north


@dataclass(frozen=True, slots=True)
class Summary(Event):
    kind: ClassVar[str] = "summary"
    counts: dict[str, int] = field(default_factory=dict)
    reconstruction_error_m: dict[str, float | None] = field(default_factory=dict)


ALERT_KINDS = frozenset(
    {SpoofingDetected.kind, SpoofingCleared.kind, GpsLost.kind, GpsRestored.kind}
)


def _rounded(value: Any) -> Any:
    """Round floats so that output is stable across platforms (1e-9 deg ~ 0.1 mm); non-finite is null."""
    if isinstance(value, float):
        return round(value, 9) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value
