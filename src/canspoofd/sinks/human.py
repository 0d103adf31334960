"""Events as one readable line each, for the demo and a terminal."""

from __future__ import annotations

import datetime as dt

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


def _clock(t: float) -> str:
    return dt.datetime.fromtimestamp(t, tz=dt.UTC).strftime("%H:%M:%S.%f")[:-4]


def format_event(event: Event, *, start_time: float | None = None) -> str:
    rel = f" (+{event.time - start_time:6.1f} s)" if start_time is not None else ""
    head = f"{_clock(event.time)}{rel}  "
    if isinstance(event, Started):
        return f"{head}started: {event.vehicle}, method {event.method}, detector {event.detector}"
    if isinstance(event, SpoofingDetected):
        return (
            f"{head}SPOOFING DETECTED  GPS {event.gps.lat:.6f},{event.gps.lon:.6f} is {event.distance_m:.1f} m "
            f"from the reconstruction {event.reconstructed.lat:.6f},{event.reconstructed.lon:.6f} "
            f"[{event.test} {event.statistic:.1f} > {event.gate:.1f}, {event.method}/{event.detector}]"
        )
    if isinstance(event, SpoofingCleared):
        return f"{head}spoofing cleared: GPS back within {event.distance_m:.1f} m of the reconstruction"
    if isinstance(event, GpsLost):
        return f"{head}GPS lost (last fix {event.time - event.last_fix_time:.1f} s ago): dead reckoning"
    if isinstance(event, GpsRestored):
        return f"{head}GPS restored after {event.outage_s:.1f} s"
    if isinstance(event, Position):
        return f"{head}position {event.lat:.6f},{event.lon:.6f} ({event.source})"
    if isinstance(event, Summary):
        err = event.reconstruction_error_m
        c = event.counts
        mean = f"{err['mean']:.2f}" if err.get("mean") is not None else "n/a"
        peak = f"{err['max']:.2f}" if err.get("max") is not None else "n/a"
        return (
            f"{head}summary: {c.get('frames', 0)} frames, {c.get('speed_samples', 0) + c.get('steering_samples', 0)}"
            f" samples, {c.get('fixes', 0)} fixes, {c.get('bad_inputs', 0)} bad inputs, "
            f"{c.get('alerts', 0)} alerts; reconstruction error mean {mean} m, max {peak} m"
        )
    return f"{head}{event.kind}"
