"""Events as one readable line each, for the demo and a terminal.

An alarm says in words which test failed and by how much. The consistency tests' statistics are
normalised innovations squared (NIS): for one test on one fix, its square root is how many
standard deviations (sigma) of the expected error GPS is off by; a window's statistic is the sum
of its fixes' NIS. The paper's rule compares the distance itself, in metres.
"""

from __future__ import annotations

import datetime as dt
import math

from canspoofd.model.events import (
    Event,
    GpsLost,
    GpsRestored,
    Position,
    SpoofingCleared,
    SpoofingDetected,
    Started,
    Summary,
)

# What each single-fix test compares GPS with, as the alarm says it.
SINGLE_FIX_TESTS = {
    "position": "GPS position is away from where the car's motion puts it",
    "horizon": "GPS position is away from dead reckoning from an anchor 10-60 s back",
    "speed": "GPS speed differs from the car's wheel speed",
    "course": "GPS course differs from the car's heading (steering and speed)",
    "clock": "the receiver's clock stepped unlike the system clock",
}
# The windowed tests add one test's NIS up over its window: a slow drift under the single gate.
WINDOW_TESTS = {
    "position_window": "GPS position kept drifting from the car's estimate",
    "speed_window": "GPS speed kept differing from the car's wheel speed",
    "course_window": "GPS course kept differing from the car's heading",
}


def _clock(t: float) -> str:
    return dt.datetime.fromtimestamp(t, tz=dt.UTC).strftime("%H:%M:%S.%f")[:-4]


def plural(n: int, noun: str, nouns: str | None = None) -> str:
    """``1 alert``, ``2 alerts``; ``nouns`` where the plural is not noun + s (``fixes``)."""
    return f"{n} {noun if n == 1 else nouns or noun + 's'}"


def _sigma(nis: float) -> str:
    return f"{math.sqrt(nis):.1f} sigma" if nis >= 0.0 and math.isfinite(nis) else "n/a"


def explain(event: SpoofingDetected) -> str:
    """What disagreed, in words and units, then the test's own figures."""
    if event.test == "distance":  # the paper's rule: both figures are metres
        return (
            f"GPS is {event.statistic:.1f} m from the car's dead-reckoned position, "
            f"over the {event.gate:.1f} m threshold"
        )
    figures = f"(test {event.test}: {event.statistic:.1f} against a gate of {event.gate:.1f})"
    away = f"GPS is {event.distance_m:.1f} m from the car's estimate"
    if event.test in SINGLE_FIX_TESTS:
        return (
            f"{SINGLE_FIX_TESTS[event.test]} by {_sigma(event.statistic)} of the expected error, "
            f"over the gate of {_sigma(event.gate)}; {away} {figures}"
        )
    if event.test in WINDOW_TESTS and event.gate > 0.0:
        return (
            f"{WINDOW_TESTS[event.test]}: over the test's window, "
            f"{event.statistic / event.gate:.1f} times what the noise allows; {away} {figures}"
        )
    return f"GPS failed the {event.test or 'unnamed'} test; {away} {figures}"


def format_event(event: Event, *, start_time: float | None = None) -> str:
    rel = f" (+{event.time - start_time:6.1f} s)" if start_time is not None else ""
    head = f"{_clock(event.time)}{rel}  "
    if isinstance(event, Started):
        return f"{head}started: {event.vehicle}, method {event.method}, detector {event.detector}"
    if isinstance(event, SpoofingDetected):
        return (
            f"{head}SPOOFING DETECTED: {explain(event)} "
            f"[GPS {event.gps.lat:.6f},{event.gps.lon:.6f}, "
            f"car {event.reconstructed.lat:.6f},{event.reconstructed.lon:.6f}; "
            f"{event.method}/{event.detector}]"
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
