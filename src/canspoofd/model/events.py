"""What flows out of the core: one event schema for stdout, the socket and files.

Each event serialises to one JSON object with an ``event`` key naming its kind.
``time`` is always the time of the evidence in UNIX seconds.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Literal

from canspoofd.model.samples import JammingFlag, SpoofingFlag

# What the car was doing, from CAN (its speed and yaw rate), as an alarm reports it.
Manoeuvre = Literal["stopped", "straight", "turning left", "turning right"]
# Why an alarm ended: its fixes agreed with a reconstruction that vouched for the car, or a CAN
# outage left no reconstruction that could (GPS is then trusted as at start-up).
ClearCause = Literal["consistent", "reconstruction_lost"]


@dataclass(frozen=True, slots=True)
class LatLon:
    lat: float
    lon: float


@dataclass(frozen=True, slots=True)
class Figure:
    """One learned figure of the car or the receiver: its value and 1-sigma uncertainty."""

    value: float
    sigma: float | None = None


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
class Disagreement:
    """What the test that raised an alarm compared, in physical units, and what the car was doing.

    A figure the test does not compare is None. Differences are GPS's less the car's; a course
    difference is wrapped to [-180, 180), positive where GPS points clockwise of the car.

    - ``position_offset_m``: a position test's (``distance``, ``position``, ``horizon``,
      ``position_window``) distance from GPS to the position it tested against: the re-anchored
      track, the filter (with the receiver's bias and latency), or the oldest dead-reckoning run;
    - ``gps_speed_mps``, ``car_speed_mps``: the speed tests' receiver speed and CAN's;
    - ``gps_course_deg``, ``car_course_deg``: the course tests' course over ground and the car's
      heading, clockwise from north;
    - ``clock_offset_s``: the clock test's step of the receiver's UTC against the receive clock.
    """

    manoeuvre: Manoeuvre | None = None
    position_offset_m: float | None = None
    gps_speed_mps: float | None = None
    car_speed_mps: float | None = None
    speed_difference_mps: float | None = None
    gps_course_deg: float | None = None
    car_course_deg: float | None = None
    course_difference_deg: float | None = None
    clock_offset_s: float | None = None


@dataclass(frozen=True, slots=True)
class ReceiverReport:
    """What the receiver itself said last of its signals (u-blox UBX, ``core.ubx``): its
    spoofing and jamming flags, its jamming indicator (0-255), and how old each word was at the
    event (None: it never said)."""

    spoofing: SpoofingFlag = "unknown"
    jamming: JammingFlag = "unknown"
    jam_indicator: int | None = None
    spoofing_age_s: float | None = None
    jamming_age_s: float | None = None


@dataclass(frozen=True, slots=True)
class SpoofingDetected(Event):
    """GPS disagreed with the car: where each said it was, and the test that failed.

    ``test`` is the paper's ``distance`` (``statistic`` and ``gate`` in metres), or one of the
    consistency tests: ``position``, ``horizon``, ``speed``, ``course``, ``clock`` (a normalised
    innovation squared against its chi-square gate), or ``position_window``, ``speed_window``,
    ``course_window`` (their sum over the window, against the summed gate), or ``receiver``: the
    receiver itself said spoofing (``statistic`` 2 indicated, 3 affirmed) or critical jamming
    (3), against a gate of 2. ``disagreement`` says what the test compared in metres, m/s,
    degrees or seconds, and what the car was doing; ``receiver`` what the receiver said, if it
    says anything (UBX).
    """

    kind: ClassVar[str] = "spoofing_detected"
    gps: LatLon = LatLon(0.0, 0.0)
    reconstructed: LatLon = LatLon(0.0, 0.0)
    distance_m: float = 0.0
    method: str = ""
    detector: str = ""
    test: str = ""
    statistic: float = 0.0
    gate: float = 0.0
    disagreement: Disagreement = Disagreement()
    receiver: ReceiverReport | None = None


@dataclass(frozen=True, slots=True)
class ClearReason:
    """Why GPS is trusted again: the tests that passed, for how long, and how far apart.

    - ``tests``: every test that judged the fixes of the clearing stretch, all under their gates;
    - ``consistent_s``: how long they all passed, the fixes in a row (``fixes``);
    - ``offset_m``: GPS's distance from the reconstruction at the clearing fix;
    - ``reconstruction_sigma_m``: the 1-sigma of the position test then (``consistency``: the
      reconstruction's uncertainty with the receiver's noise and bias), what the car vouches for
      (a clearing needs it under ``vouch_sigma_m``);
    - ``step_m``: how far the receiver's position stepped at the alarm, when it was a step too
      small to be a jump (``consistency``: surely under 30 m; None when there was none);
    - ``cause``: ``consistent`` (the above), or ``reconstruction_lost``: CAN fell silent for
      ``can_outage_s`` while the alarm was latched, and after it the reconstruction no longer
      vouched for the car (``reconstruction_sigma_m`` over ``vouch_sigma_m``; the paper's track
      never does), or (``can_outage_s`` None; ``consistency``) the CAN log's clock stepped and
      the pose started again: nobody knows how the car moved meanwhile, so the estimate starts
      again from the fixes, as at start-up, and ``tests`` is empty.

    For ``consistency`` the reconstruction is the probation run that judged the fixes since the
    alarm; the event's own ``distance_m`` is GPS's from the dead reckoning that was published.
    """

    tests: tuple[str, ...] = ()
    consistent_s: float = 0.0
    fixes: int = 0
    offset_m: float | None = None
    reconstruction_sigma_m: float | None = None
    vouch_sigma_m: float | None = None
    step_m: float | None = None
    cause: ClearCause = "consistent"
    can_outage_s: float | None = None


@dataclass(frozen=True, slots=True)
class SpoofingCleared(Event):
    kind: ClassVar[str] = "spoofing_cleared"
    gps: LatLon = LatLon(0.0, 0.0)
    reconstructed: LatLon = LatLon(0.0, 0.0)
    distance_m: float = 0.0
    method: str = ""
    detector: str = ""
    reason: ClearReason = ClearReason()
    receiver: ReceiverReport | None = None


@dataclass(frozen=True, slots=True)
class Calibration(Event):
    """What the car's figures are learned to be, as they converge (and once more at the end).

    ``figures`` by name (``steering_ratio``, ``steering_offset_deg``, ``speed_scale``,
    ``gps_latency_s``, ``curvature_coeffs``); ``source`` the learner: the estimator's states
    (``estimator``) or the span learner (``online``); ``converged`` the figures whose uncertainty
    is down to a calibrated profile's.
    """

    kind: ClassVar[str] = "calibration"
    source: str = ""
    figures: dict[str, Figure] = field(default_factory=dict)
    converged: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class GpsOffset(Event):
    """Replay only: the constant offset of the GPS log's clock against the CAN log's, as estimated
    and applied (fix times moved by ``-offset_s``), with its 1-sigma and how it was found."""

    kind: ClassVar[str] = "gps_offset"
    offset_s: float = 0.0
    sigma_s: float | None = None
    method: str = ""  # auto | given
    samples: int = 0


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


IntegrityStateName = Literal["UNKNOWN", "OK", "SUSPECT", "MITIGATED", "DETECTED"]
# Why the integrity state changed: what the engine saw at the input that changed it.
IntegrityReason = Literal[
    "no_fix_tested",
    "gps_lost",
    "no_can",
    "consistent",
    "fix_failed_test",
    "receiver_not_vouching",
    "spoofing_detected",
    "reconstruction_published",
    "no_reconstruction",
]


@dataclass(frozen=True, slots=True)
class IntegrityState(Event):
    """The integrity state changed (``core.integrity``): one event per change, never repeated.

    ``mavlink`` is MAVLink's ``GPS_SPOOFING_STATE`` for the new state (0 unknown, 1 ok,
    2 mitigated, 3 detected).
    """

    kind: ClassVar[str] = "state"
    state: IntegrityStateName = "UNKNOWN"
    previous: IntegrityStateName = "UNKNOWN"
    mavlink: int = 0
    reason: IntegrityReason = "no_fix_tested"
    receiver: ReceiverReport | None = None


@dataclass(frozen=True, slots=True)
class Summary(Event):
    kind: ClassVar[str] = "summary"
    counts: dict[str, int] = field(default_factory=dict)
    reconstruction_error_m: dict[str, float | None] = field(default_factory=dict)
    # What the estimator learned of the car by the end (the latest ``calibration`` event's).
    calibration: dict[str, Figure] = field(default_factory=dict)
    # The integrity state at the end (``core.integrity``).
    state: IntegrityStateName = "UNKNOWN"


ALERT_KINDS = frozenset(
    {SpoofingDetected.kind, SpoofingCleared.kind, GpsLost.kind, GpsRestored.kind}
)


def _rounded(value: Any) -> Any:
    """Floats rounded for output stable across platforms (1e-9 deg ~ 0.1 mm); non-finite is null."""
    if isinstance(value, float):
        return round(value, 9) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value
