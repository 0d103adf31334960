"""Events as one readable line each, for the demo and a terminal; times are UTC.

An alarm is one sentence: what disagreed, in metres, m/s, degrees or seconds (the event's
``disagreement``), what the car was doing, then the test's own figures. The consistency tests'
figures are normalised innovations squared (NIS) against a chi-square gate, a window's the sum of
its fixes' NIS; the paper's rule compares the distance itself, in metres.
"""

from __future__ import annotations

import datetime as dt

from canspoofd.model.events import (
    Calibration,
    Disagreement,
    Event,
    GpsLost,
    GpsRestored,
    IntegrityState,
    Manoeuvre,
    Position,
    SpoofingCleared,
    SpoofingDetected,
    Started,
    Summary,
)

STATE_SAYS = {
    "UNKNOWN": "nothing to judge GPS by",
    "OK": "GPS agrees with the car",
    "SUSPECT": "GPS disagrees, not yet an alarm",
    "MITIGATED": "spoofing, the reconstruction stands in for GPS",
    "DETECTED": "spoofing, and no reconstruction to stand in",
}
DOING: dict[Manoeuvre, str] = {
    "stopped": "while the car is stopped",
    "straight": "while the car drives straight",
    "turning left": "while the car turns left",
    "turning right": "while the car turns right",
}
# Each position test's reference point, as the alarm names it.
POSITION_TESTS = {
    "distance": "the car's dead-reckoned position",
    "position": "where the car's motion puts it",
    "horizon": "the car's dead reckoning from an anchor 10-60 s back",
    "position_window": "where the car's motion puts it",
}
# The tests whose figures are a sum over a window, not one fix's.
WINDOW_TESTS = frozenset({"position_window", "speed_window", "course_window"})


def _clock(t: float) -> str:
    return dt.datetime.fromtimestamp(t, tz=dt.UTC).strftime("%H:%M:%S.%f")[:-4] + " UTC"


def plural(n: int, noun: str, nouns: str | None = None) -> str:
    """``1 alert``, ``2 alerts``; ``nouns`` where the plural is not noun + s (``fixes``)."""
    return f"{n} {noun if n == 1 else nouns or noun + 's'}"


def _side(difference_deg: float) -> str:
    """Which way GPS's course points from the car's: clockwise is to the right."""
    return "to the right" if difference_deg > 0.0 else "to the left"


def _what(test: str, d: Disagreement, distance_m: float) -> str:
    """What disagreed, in the units of what the test compared."""
    windowed = test in WINDOW_TESTS
    verb = "kept differing" if windowed else "differs"
    base = test.removesuffix("_window")
    if test in POSITION_TESTS:
        offset_m = distance_m if d.position_offset_m is None else d.position_offset_m
        if windowed:
            return f"GPS kept drifting from {POSITION_TESTS[test]}, {offset_m:.1f} m away now"
        return f"GPS is {offset_m:.1f} m from {POSITION_TESTS[test]}"
    if (
        base == "speed"
        and d.gps_speed_mps is not None
        and d.car_speed_mps is not None
        and d.speed_difference_mps is not None
    ):
        return (
            f"the GPS speed ({d.gps_speed_mps:.1f} m/s) {verb} from the car's "
            f"({d.car_speed_mps:.1f} m/s) by {abs(d.speed_difference_mps):.1f} m/s"
        )
    if (
        base == "course"
        and d.gps_course_deg is not None
        and d.car_course_deg is not None
        and d.course_difference_deg is not None
    ):
        return (
            f"the GPS course ({d.gps_course_deg:.0f}°) {verb} from the car's "
            f"({d.car_course_deg:.0f}°) by {abs(d.course_difference_deg):.0f}° "
            f"{_side(d.course_difference_deg)}"
        )
    if test == "clock" and d.clock_offset_s is not None:
        way = "ahead of" if d.clock_offset_s > 0.0 else "behind"
        return f"the receiver's clock jumped {abs(d.clock_offset_s):.1f} s {way} the receive clock"
    # A test this sink has no words for, or a window whose test had no residual on this fix.
    return f"GPS failed the {test or 'unnamed'} test, {distance_m:.1f} m from the car's estimate"


def _figures(event: SpoofingDetected) -> str:
    if event.test == "distance":
        return f"distance test: {event.statistic:.1f} m against a threshold of {event.gate:.1f} m"
    summed = "a sum of " if event.test in WINDOW_TESTS else ""
    return f"{event.test} test: {summed}{event.statistic:.1f} against a gate of {event.gate:.1f}"


def explain(event: SpoofingDetected) -> str:
    """What disagreed, in words and units, what the car was doing, then the test's own figures."""
    d = event.disagreement
    what = _what(event.test, d, event.distance_m)
    doing = f" {DOING[d.manoeuvre]}" if d.manoeuvre is not None else ""
    return f"{what}{doing} ({_figures(event)})"


def format_event(event: Event, *, start_time: float | None = None) -> str:
    rel = f" (+{event.time - start_time:6.1f} s)" if start_time is not None else ""
    head = f"{_clock(event.time)}{rel}  "
    if isinstance(event, Started):
        return f"{head}started: {event.vehicle}, method {event.method}, detector {event.detector}"
    if isinstance(event, SpoofingDetected):
        return f"{head}SPOOFING DETECTED: {explain(event)}"
    if isinstance(event, SpoofingCleared) and event.reason.cause == "reconstruction_lost":
        why = (
            f"CAN was silent {event.reason.can_outage_s:.1f} s"
            if event.reason.can_outage_s is not None
            else "the CAN log's clock stepped and the pose started again"
        )
        return (
            f"{head}alarm ended: {why} and the car can no longer vouch for where it is: GPS "
            f"trusted as at start-up ({event.distance_m:.1f} m from the dead reckoning)"
        )
    if isinstance(event, SpoofingCleared):
        return (
            f"{head}spoofing cleared: GPS agrees with the car again "
            f"({event.distance_m:.1f} m from its estimate)"
        )
    if isinstance(event, GpsLost):
        ago_s = event.time - event.last_fix_time
        return f"{head}GPS lost (last fix {ago_s:.1f} s ago): dead reckoning"
    if isinstance(event, GpsRestored):
        return f"{head}GPS restored after {event.outage_s:.1f} s"
    if isinstance(event, Calibration):
        figures = ", ".join(
            f"{name} {f.value:.4g}" + (f" ± {f.sigma:.2g}" if f.sigma is not None else "")
            for name, f in event.figures.items()
        )
        done = f"; converged: {', '.join(event.converged)}" if event.converged else ""
        return f"{head}calibration ({event.source}): {figures}{done}"
    if isinstance(event, IntegrityState):
        said = STATE_SAYS.get(event.state, event.state)
        return f"{head}integrity {event.previous} -> {event.state}: {said} ({event.reason})"
    if isinstance(event, Position):
        return f"{head}position {event.lat:.6f},{event.lon:.6f} ({event.source})"
    if isinstance(event, Summary):
        err = event.reconstruction_error_m
        c = event.counts
        mean = f"{err['mean']:.2f} m" if err.get("mean") is not None else "n/a"
        peak = f"{err['max']:.2f} m" if err.get("max") is not None else "n/a"
        samples = c.get("speed_samples", 0) + c.get("steering_samples", 0)
        tally = ", ".join(
            (
                plural(c.get("frames", 0), "frame"),
                plural(samples, "sample"),
                plural(c.get("fixes", 0), "fix", "fixes"),
                plural(c.get("bad_inputs", 0), "bad input"),
                plural(c.get("alerts", 0), "alert"),
            )
        )
        return (
            f"{head}summary: {tally}; "
            f"reconstruction error against trusted GPS: mean {mean}, max {peak}"
        )
    return f"{head}{event.kind}"
