"""Side-by-side evaluation: reconstruction error, detection delay and false alarms per drive.

Reconstruction error is measured on fixes before the attack starts (the
whole drive when there is none): how far trusted GPS is from the
reconstruction it is tested against (the paper's re-anchored dead
reckoning, or the estimator's prediction before the fix updates it). A
false alarm is a spoofing_detected raised before the attack starts, or
anywhere on a drive without one (a GPS dropout is not an attack).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from pathlib import Path
from statistics import mean, median

from canspoofd.core.engine import DetectorName, Engine, Method
from canspoofd.core.estimator.ekf import LAT
from canspoofd.core.estimator.pipeline import EstimatorPipeline
from canspoofd.data import list_fixtures
from canspoofd.model.events import Event, GpsRestored, Position, SpoofingDetected
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.model.samples import GpsFix
from canspoofd.offline.replay import Drive, load_drive, replay_drive

# The paper's Table of results on its OpenXC drives (Method I, Method II).
PAPER = {
    "kinematic": {"mean_m": 10.13, "max_m": 18.57, "delay_s": 18.0},
    "regression": {"mean_m": 6.25, "max_m": 12.92, "delay_s": 15.0},
}
SPOOFING_ATTACKS = frozenset({"turn", "jump", "drift", "freeze", "delay", "push"})


@dataclass(frozen=True, slots=True)
class Case:
    name: str
    profile: VehicleProfile
    drive: Drive
    attack: str = "none"
    attack_start: float | None = None
    source: str = "fixture"  # fixture | real
    # Cases summarised as one row (the same attack at each turn of a drive).
    group: str | None = None
    # Cut 30 s dropouts into it for the fallback table (the real drives as shipped).
    dropouts: bool = False


@dataclass(frozen=True, slots=True)
class Result:
    case: str
    source: str
    attack: str
    method: str
    detector: str
    mean_error_m: float | None
    max_error_m: float | None
    fixes: int
    detection_delay_s: float | None  # None: no attack, or missed
    detected: bool | None  # None: nothing to detect
    false_alarms: int
    hours: float
    group: str | None = None


def fixture_cases(directory: Path | None = None) -> list[Case]:
    """Every drive in ``directory`` (default: the bundled ones), with the profile that made it."""
    cases = []
    for fixture in list_fixtures(directory):
        profile = load_profile(fixture.profile_path)
        cases.append(
            Case(
                fixture.name,
                profile,
                load_drive(profile, fixture.can_log, fixture.nmea),
                fixture.attack,
                fixture.attack_start,
            )
        )
    return cases


def evaluate_case(
    case: Case, method: Method, detector: DetectorName = "paper"
) -> tuple[Result, Engine, list[Event]]:
    engine = Engine(profile=case.profile, method=method, detector_name=detector, record_trace=True)
    events = replay_drive(engine, case.drive)
    start = case.attack_start if case.attack in SPOOFING_ATTACKS else None
    # Tested while GPS was trusted: after a (false) alarm the frozen reconstruction says nothing
    # about accuracy.
    clean = [
        p.distance_m
        for p in engine.trace
        if (start is None or p.time < start) and p.verdict in ("trusted", "suspect", "detected")
    ]
    alarms = [e for e in events if isinstance(e, SpoofingDetected)]
    false_alarms = [e for e in alarms if start is None or e.time < start]
    hits = [e for e in alarms if start is not None and e.time >= start]
    fixes = case.drive.fixes
    hours = (fixes[-1].time - fixes[0].time) / 3600.0 if len(fixes) > 1 else 0.0
    result = Result(
        case=case.name,
        source=case.source,
        attack=case.attack,
        method=method,
        detector=detector,
        mean_error_m=mean(clean) if clean else None,
        max_error_m=max(clean) if clean else None,
        fixes=len(clean),
        detection_delay_s=(hits[0].time - start) if hits and start is not None else None,
        detected=None if start is None else bool(hits),
        false_alarms=len(false_alarms),
        hours=hours,
        group=case.group,
    )
    return result, engine, events


def markdown_table(results: list[Result]) -> str:
    lines = [
        "| drive | source | attack | method | detector | mean error | max error | detection delay "
        "| false alarms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for method, fig in PAPER.items():
        lines.append(
            f"| the paper's OpenXC drives | paper | turn | {_method(method)} | paper | "
            f"{fig['mean_m']:.2f} m | {fig['max_m']:.2f} m | {fig['delay_s']:.0f} s | — |"
        )
    done: set[tuple[str, str, str]] = set()
    for r in results:
        if r.group is None:
            lines.append(_row(r.case, r.source, r.attack, r.method, r.detector, [r]))
        elif (r.group, r.method, r.detector) not in done:
            done.add((r.group, r.method, r.detector))
            members = [
                m
                for m in results
                if (m.group, m.method, m.detector) == (r.group, r.method, r.detector)
            ]
            lines.append(_row(r.group, r.source, r.attack, r.method, r.detector, members))
    return "\n".join(lines)


@dataclass(frozen=True, slots=True)
class Fallback:
    """The backup position at the end of a GPS dropout cut into a real drive, against the fixes
    withheld."""

    case: str
    method: str
    detector: str
    dropout_s: float
    errors_m: tuple[float, ...]  # one per start point
    # How much later the receiver's track was read (its latency, for the estimator).
    lag_s: float = 0.0


def dropout_fallback(
    case: Case,
    method: Method,
    detector: DetectorName,
    *,
    dropout_s: float = 30.0,
    every_s: float = 5.0,
    warmup_s: float = 15.0,
) -> Fallback:
    """Cut ``dropout_s`` of fixes at every ``every_s`` from ``warmup_s`` on; compare the last
    reconstructed position before GPS is back with the real fixes withheld.

    The only truth is the receiver's own track, which lags the car by its latency. The paper's
    reconstruction is anchored on that track, so it is compared with it at the same time. The
    estimator's says where the car is now, so it is compared with the track one latency later:
    the latency its filter learned on the whole drive, undisturbed (``Fallback.lag_s``).
    """
    fixes = case.drive.fixes
    lag_s = 0.0
    if detector != "paper":
        _, clean, _ = evaluate_case(case, method, detector)
        pipeline = clean.pipeline
        if isinstance(pipeline, EstimatorPipeline) and pipeline.estimator.filter is not None:
            lag_s = float(pipeline.estimator.filter.s[LAT])
    errors: list[float] = []
    start = fixes[0].time + warmup_s
    while start + dropout_s < fixes[-1].time - 1.0:
        kept = [f for f in fixes if not start <= f.time < start + dropout_s]
        engine = Engine(profile=case.profile, method=method, detector_name=detector, positions=True)
        last: Position | None = None
        for event in replay_drive(engine, replace(case.drive, fixes=kept)):
            if isinstance(event, Position) and event.source == "reconstructed":
                last = event
            elif isinstance(event, GpsRestored):
                break
        if last is not None and engine.frame is not None:
            errors.append(distance_to_track(engine, last, fixes, lag_s))
        start += every_s
    return Fallback(case.name, method, detector, dropout_s, tuple(errors), lag_s)


def distance_to_track(
    engine: Engine, pos: Position, fixes: list[GpsFix], lag_s: float = 0.0
) -> float:
    """Distance from a position to the real track, interpolated between its fixes, ``lag_s``
    later."""
    assert engine.frame is not None
    when = pos.time + lag_s
    i = max(1, min(bisect.bisect_left([f.time for f in fixes], when), len(fixes) - 1))
    a, b = fixes[i - 1], fixes[i]
    w = (when - a.time) / (b.time - a.time) if b.time > a.time else 0.0
    ax, ay = engine.frame.to_xy(a.lat_deg, a.lon_deg)
    bx, by = engine.frame.to_xy(b.lat_deg, b.lon_deg)
    x, y = engine.frame.to_xy(pos.lat, pos.lon)
    return math.hypot(x - (ax + w * (bx - ax)), y - (ay + w * (by - ay)))


def fallback_table(rows: list[Fallback]) -> str:
    lines = [
        "| drive | method | detector | dropouts | track read later by | mean error at the end "
        "| max |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.errors_m:
            lines.append(
                f"| {r.case} | {_method(r.method)} | {r.detector} | "
                f"{len(r.errors_m)} x {r.dropout_s:g} s | {r.lag_s:.2f} s | "
                f"{mean(r.errors_m):.1f} m | {max(r.errors_m):.1f} m |"
            )
    return "\n".join(lines)


def _row(
    name: str, source: str, attack: str, method: str, detector: str, members: list[Result]
) -> str:
    def num(v: float | None) -> str:
        return "—" if v is None or math.isnan(v) else f"{v:.2f} m"

    errors = [m.mean_error_m for m in members if m.mean_error_m is not None]
    peaks = [m.max_error_m for m in members if m.max_error_m is not None]
    delays = [m.detection_delay_s for m in members if m.detection_delay_s is not None]
    expected = [m for m in members if m.detected is not None]
    if not expected:
        delay = "—"
    elif len(members) == 1:
        delay = f"{delays[0]:.1f} s" if delays else "**missed**"
    else:
        delay = f"{len(delays)}/{len(expected)} detected" + (
            f"; median {median(delays):.1f} s, max {max(delays):.1f} s" if delays else ""
        )
    return (
        f"| {name} | {source} | {attack} | {_method(method)} | {detector} | "
        f"{num(mean(errors) if errors else None)} | "
        f"{num(max(peaks) if peaks else None)} | {delay} | {sum(m.false_alarms for m in members)} |"
    )


def _method(method: str) -> str:
    return "I (kinematic)" if method == "kinematic" else "II (regression)"
