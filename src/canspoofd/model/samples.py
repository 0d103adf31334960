"""What flows into the core: timestamped, unit-normalised samples.

Every time is UNIX seconds: the frame's or sentence's log time in replay,
its receive time live. Units are SI and in the field names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, slots=True)
class SpeedSample:
    time: float
    speed_mps: float


@dataclass(frozen=True, slots=True)
class SteeringSample:
    """Steering-wheel angle, positive turning the car left (counter-clockwise)."""

    time: float
    steering_wheel_rad: float


@dataclass(frozen=True, slots=True)
class GpsFix:
    """One receiver epoch: RMC position and motion, GGA quality when seen."""

    time: float
    lat_deg: float
    lon_deg: float
    speed_mps: float | None = None
    course_deg: float | None = None
    quality: int | None = None
    satellites: int | None = None
    hdop: float | None = None
    # The receiver's own UTC for the epoch; `time` may be the receive time.
    utc_time: float | None = None


CanSample = SpeedSample | SteeringSample

# What a receiver says of its own signals (u-blox UBX), worst last.
SpoofingFlag = Literal["unknown", "none", "indicated", "affirmed"]
JammingFlag = Literal["unknown", "ok", "warning", "critical"]


@dataclass(frozen=True, slots=True)
class ReceiverStatus:
    """One integrity message of the receiver's: its spoofing and jamming flags (``None``: this
    message does not say) and its jamming indicator (0-255, MON-HW / MON-RF)."""

    time: float
    message: str  # the UBX message: NAV-STATUS, SEC-SIG, MON-HW or MON-RF
    spoofing: SpoofingFlag | None = None
    jamming: JammingFlag | None = None
    jam_indicator: int | None = None
