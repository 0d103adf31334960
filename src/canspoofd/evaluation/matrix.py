"""The scenario matrix: every attack on simulated drives over many seeds, every method and detector.

Each seed is one car whose profile is slightly wrong, as in a real car: its
true steering ratio, steering offset and speed scale are drawn from the
seed, within +-5 %, +-1.5 deg and +-1 %, while the detector keeps using the
shipped profile. Each (scenario, seed) is one route and one drive; every
attack of the grid is applied to that same drive from ``ONSET_S`` on (the
paper's turn: at the first intersection after it), so the attacks compare
on equal terms.

Per drive, method and detector it measures what ``evaluate_case`` does
(detected, delay, false alarms). The clean drives also give the open-loop
reconstruction error (anchored on the truth, CAN only, after 10, 30 and
60 s), and the dropouts the fallback error (the engine's last reconstructed
position before the fix is back, against the truth).

Pure: no printing, no files. The command (``canspoofd evaluate --matrix``) writes them.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from canspoofd import data
from canspoofd.core import engine as engine_module
from canspoofd.core.engine import DetectorName, Engine, Method, TracePoint, build_model
from canspoofd.core.kinematics import Pose
from canspoofd.core.paper.integrator import StreamingIntegrator
from canspoofd.evaluation.scoring import Case, evaluate_case
from canspoofd.model.events import Event, GpsRestored, Position
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.model.samples import SpeedSample, SteeringSample
from canspoofd.offline.replay import Drive, decode_drive, replay_drive
from canspoofd.sim.roads import SCENARIOS, RoadKind
from canspoofd.sim.simulate import AttackSpec, SimConfig, simulate
from canspoofd.sim.simulate import SimulatedDrive as SimDrive
from canspoofd.sources.logs import FrameRecord

ONSET_S = 90.0
OPEN_LOOP_HORIZONS_S = (10.0, 30.0, 60.0)
OPEN_LOOP_FIRST_S = 30.0
OPEN_LOOP_EVERY_S = 20.0
RATIO_ERROR = 0.05
OFFSET_ERROR_DEG = 1.5
SPEED_SCALE_ERROR = 0.01
NO_DETECTION = frozenset({"none", "dropout"})


@dataclass(frozen=True, slots=True)
class Scenario:
    """One drive of the matrix: a road, a seed (the car and the route) and an attack."""

    scenario: RoadKind
    seed: int
    label: str  # e.g. "drift 0.3 m/s"
    attack: AttackSpec
    duration_s: float

    @property
    def kind(self) -> str:
        return self.attack.kind


def attack_grid(scenario: RoadKind, *, quick: bool = False) -> list[tuple[str, AttackSpec]]:
    """The attacks of one scenario; the paper's turn only in town (a highway has no junctions)."""
    at = ONSET_S
    grid = [("none", AttackSpec("none"))]
    if scenario == "urban":
        grid.append(("turn", AttackSpec("turn", start_s=at)))
    grid += [
        (f"jump {m:g} m", AttackSpec("jump", start_s=at, jump_m=m)) for m in (10.0, 30.0, 100.0)
    ]
    grid += [
        (f"drift {v:g} m/s", AttackSpec("drift", start_s=at, drift_mps=v))
        for v in (0.1, 0.3, 1.0, 3.0)
    ]
    grid.append(("freeze", AttackSpec("freeze", start_s=at)))
    grid += [
        (f"delay {d:g} s", AttackSpec("delay", start_s=at, delay_s=d)) for d in (1.0, 3.0, 10.0)
    ]
    grid.append(("push 3 s", AttackSpec("push", start_s=at, delay_s=3.0)))
    grid += [
        (f"dropout {d:g} s", AttackSpec("dropout", start_s=at, dropout_s=d)) for d in (30.0, 120.0)
    ]
    if quick:
        keep = {
            "none",
            "turn",
            "jump 30 m",
            "drift 3 m/s",
            "freeze",
            "delay 3 s",
            "push 3 s",
            "dropout 30 s",
        }
        grid = [g for g in grid if g[0] in keep]
    return grid


def scenarios(seeds: int, duration_s: float, *, quick: bool = False) -> list[Scenario]:
    return [
        Scenario(road, seed, label, spec, duration_s)
        for road in SCENARIOS  # urban, then highway
        for seed in range(seeds)
        for label, spec in attack_grid(road, quick=quick)
    ]


def car_errors(seed: int, profile: VehicleProfile) -> dict[str, float]:
    """The true car behind the (slightly wrong) profile: drawn from the seed alone."""
    draw = np.random.default_rng([seed, 0xCA7]).uniform(-1.0, 1.0, 3)
    return {
        "true_steering_ratio": round(profile.steering_ratio * (1.0 + RATIO_ERROR * draw[0]), 4),
        "true_steering_offset_deg": round(OFFSET_ERROR_DEG * draw[1], 4),
        "speed_scale_error": round(SPEED_SCALE_ERROR * draw[2], 5),
    }


def sim_config(sc: Scenario, profile: VehicleProfile) -> SimConfig:
    car = car_errors(sc.seed, profile)
    return SimConfig(
        scenario=sc.scenario,
        duration_s=sc.duration_s,
        seed=sc.seed,
        attack=sc.attack,
        true_steering_ratio=car["true_steering_ratio"],
        true_steering_offset_deg=car["true_steering_offset_deg"],
        speed_scale_error=car["speed_scale_error"],
    )


def decoded(sim: SimDrive, profile: VehicleProfile) -> Drive:
    """The simulated frames and sentences decoded in memory, as load_drive decodes the files."""
    frames = (FrameRecord(f.time_us / 1e6, f.frame_id, f.data) for f in sim.frames)
    return decode_drive(profile, frames, sim.gps.lines)


def case_of(sc: Scenario, profile: VehicleProfile, sim: SimDrive, drive: Drive) -> Case:
    start = sim.config.start_time + sim.attack.start_s if sim.attack is not None else None
    return Case(
        f"{sc.scenario}_seed{sc.seed}_{sc.label.replace(' ', '')}",
        profile,
        drive,
        sc.kind,
        start,
        source="simulated",
    )


# -- one drive ----------------------------------------------------------------------------------


def run_scenario(
    sc: Scenario, profile_path: str | Path | None = None
) -> dict[str, list[dict[str, Any]]]:
    """Every measurement of one drive.

    Detection rows, open-loop errors (a clean drive) and fallback errors (a dropout).
    """
    profile = _profile(profile_path)
    sim = simulate(sim_config(sc, profile), profile)
    drive = decoded(sim, profile)
    case = case_of(sc, profile, sim, drive)
    common = {
        "scenario": sc.scenario,
        "seed": sc.seed,
        "attack": sc.kind,
        "label": sc.label,
        "onset_s": round(sim.attack.start_s, 3) if sim.attack is not None else None,
    }
    runs, fallback = [], []
    for method in engine_module.METHODS:
        for detector in engine_module.DETECTORS:
            result, _, _ = evaluate_case(case, method, detector)
            clean_h = result.hours
            if case.attack_start is not None and sc.kind not in NO_DETECTION:
                clean_h = max(case.attack_start - drive.fixes[0].time, 0.0) / 3600.0
            runs.append(
                {
                    **common,
                    "method": method,
                    "detector": detector,
                    "detected": result.detected,
                    "delay_s": _r(result.detection_delay_s),
                    "false_alarms": result.false_alarms,
                    "clean_hours": round(clean_h, 6),
                    "mean_error_m": _r(result.mean_error_m),
                    "max_error_m": _r(result.max_error_m),
                }
            )
            if sc.kind == "dropout":
                error, outage = fallback_error(sim, profile, drive, method, detector)
                fallback.append(
                    {
                        **common,
                        "method": method,
                        "detector": detector,
                        "outage_s": _r(outage),
                        "error_m": _r(error),
                    }
                )
    open_loop = []
    if sc.kind == "none":
        for method in engine_module.METHODS:
            open_loop += [
                {**common, "method": method, **row}
                for row in open_loop_errors(sim, drive, profile, method)
            ]
    return {"runs": runs, "open_loop": open_loop, "fallback": fallback}


def _path(profile_path: str | Path | None) -> Path:
    """The profile the detector uses: the given one, else the shipped demo car's."""
    return data.profile_path() if profile_path is None else Path(profile_path)


def _profile(profile_path: str | Path | None) -> VehicleProfile:
    return _load_profile(str(_path(profile_path)))


@lru_cache(maxsize=4)
def _load_profile(path: str) -> VehicleProfile:
    return load_profile(path)


def _r(value: float | None, digits: int = 3) -> float | None:
    return None if value is None or math.isnan(value) else round(value, digits)


def _truth_xy(sim: SimDrive, t_abs: float) -> tuple[float, float]:
    rel = t_abs - sim.config.start_time
    return float(sim.truth.at(rel, "x_m")), float(sim.truth.at(rel, "y_m"))


def fallback_error(
    sim: SimDrive, profile: VehicleProfile, drive: Drive, method: Method, detector: DetectorName
) -> tuple[float | None, float | None]:
    """Distance from the last reconstructed position before ``gps_restored`` to the truth then."""
    events = replay_drive(
        Engine(profile=profile, method=method, detector_name=detector, positions=True), drive
    )
    last: Position | None = None
    for event in events:
        if isinstance(event, Position) and event.source == "reconstructed":
            last = event
        elif isinstance(event, GpsRestored):
            if last is None:
                return None, event.outage_s
            x, y = sim.frame.to_xy(last.lat, last.lon)
            return math.dist((x, y), _truth_xy(sim, last.time)), event.outage_s
    return None, None


def open_loop_errors(
    sim: SimDrive,
    drive: Drive,
    profile: VehicleProfile,
    method: Method,
    horizons: Sequence[float] = OPEN_LOOP_HORIZONS_S,
) -> list[dict[str, Any]]:
    """The error at each horizon of dead reckoning on CAN alone, anchored on the truth every
    OPEN_LOOP_EVERY_S."""
    times = [s.time for s in drive.samples]
    t0_abs = sim.config.start_time
    rows = []
    start = OPEN_LOOP_FIRST_S
    while start + min(horizons) <= sim.config.duration_s - 1.0:
        anchor = t0_abs + start
        i = bisect.bisect_right(times, anchor)
        speed = next((s for s in reversed(drive.samples[:i]) if isinstance(s, SpeedSample)), None)
        steer = next(
            (s for s in reversed(drive.samples[:i]) if isinstance(s, SteeringSample)), None
        )
        if speed is None or steer is None:
            start += OPEN_LOOP_EVERY_S
            continue
        truth = sim.truth
        integrator = StreamingIntegrator(
            build_model(profile, method),
            speed_scale=profile.speed_scale,
            max_gap_s=profile.reconstruction.max_can_gap_s,
            pose=Pose(*(float(truth.at(start, k)) for k in ("x_m", "y_m", "heading_rad"))),
            time=anchor,
            speed_mps=speed.speed_mps * profile.speed_scale,
            steering_wheel_rad=steer.steering_wheel_rad,
        )
        pending = sorted(h for h in horizons if start + h <= sim.config.duration_s - 1.0)
        for sample in drive.samples[i:]:
            while pending and sample.time > anchor + pending[0]:
                h = pending.pop(0)
                pose = integrator.pose_at(anchor + h)
                rows.append(
                    {
                        "start_s": start,
                        "horizon_s": h,
                        "error_m": round(
                            math.dist((pose.x_m, pose.y_m), _truth_xy(sim, anchor + h)), 3
                        ),
                    }
                )
            if not pending:
                break
            integrator.feed(sample)
        start += OPEN_LOOP_EVERY_S
    return rows


# -- the matrix ---------------------------------------------------------------------------------

Done = Callable[[int, int, Scenario], None]


def run_matrix(
    items: Sequence[Scenario],
    *,
    profile_path: str | Path | None = None,
    workers: int = 1,
    on_done: Done | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """All drives; rows in the order of ``items`` whatever the number of workers."""
    out: dict[str, list[dict[str, Any]]] = {"runs": [], "open_loop": [], "fallback": []}
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results: Iterable[dict[str, list[dict[str, Any]]]] = pool.map(
                run_scenario, items, [str(_path(profile_path))] * len(items)
            )
            _collect(out, results, items, on_done)
    else:
        _collect(out, (run_scenario(sc, profile_path) for sc in items), items, on_done)
    return out


def _collect(
    out: dict[str, list[dict[str, Any]]],
    results: Iterable[dict[str, list[dict[str, Any]]]],
    items: Sequence[Scenario],
    on_done: Done | None,
) -> None:
    for n, (sc, result) in enumerate(zip(items, results, strict=True), 1):
        for key, rows in result.items():
            out[key].extend(rows)
        if on_done is not None:
            on_done(n, len(items), sc)


def example(
    sc: Scenario, method: Method, detector: DetectorName, profile_path: str | Path | None = None
) -> tuple[list[TracePoint], list[Event], float | None, float | None, float]:
    """One drive's trace and events for a track plot.

    Returns (trace, events, threshold, attack start, drive start).
    """
    profile = _profile(profile_path)
    sim = simulate(sim_config(sc, profile), profile)
    case = case_of(sc, profile, sim, decoded(sim, profile))
    _, engine, events = evaluate_case(case, method, detector)
    return (
        engine.trace,
        events,
        engine.detector.threshold_m,
        case.attack_start,
        sim.config.start_time,
    )


# -- aggregation --------------------------------------------------------------------------------


def _pct(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def detection_summary(
    runs: Sequence[dict[str, Any]], *, by_scenario: bool = True
) -> list[dict[str, Any]]:
    """Per attack label (and scenario), method and detector: rate, median and max delay."""
    groups: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for r in runs:
        if r["attack"] in NO_DETECTION:
            continue
        key = (r["label"], r["scenario"] if by_scenario else "both", r["method"], r["detector"])
        groups.setdefault(key, []).append(r)
    out = []
    for (label, scenario, method, detector), rows in groups.items():
        delays = [r["delay_s"] for r in rows if r["detected"]]
        out.append(
            {
                "label": label,
                "attack": rows[0]["attack"],
                "scenario": scenario,
                "method": method,
                "detector": detector,
                "runs": len(rows),
                "detected": len(delays),
                "rate": round(len(delays) / len(rows), 4),
                "median_delay_s": _pct(delays, 50),
                "max_delay_s": max(delays) if delays else None,
                "false_alarms_before_onset": sum(r["false_alarms"] for r in rows),
            }
        )
    return out


def false_alarm_summary(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """False alarms per hour: on the clean drives, and over all clean time (before the onsets,
    and the dropouts)."""
    out = []
    for method, detector in _pairs(runs):
        mine = [r for r in runs if r["method"] == method and r["detector"] == detector]
        clean = [r for r in mine if r["attack"] == "none"]
        row: dict[str, Any] = {"method": method, "detector": detector}
        dropouts = [r for r in mine if r["attack"] == "dropout"]
        for name, rows in (
            ("clean_drives", clean),
            ("dropout_drives", dropouts),
            ("all_clean_time", mine),
        ):
            alarms, hours = (
                sum(r["false_alarms"] for r in rows),
                sum(r["clean_hours"] for r in rows),
            )
            row[name] = {
                "false_alarms": alarms,
                "hours": round(hours, 4),
                "per_hour": round(alarms / hours, 3) if hours else None,
            }
        out.append(row)
    return out


def open_loop_summary(open_loop: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for method in dict.fromkeys(r["method"] for r in open_loop):
        for h in OPEN_LOOP_HORIZONS_S:
            errors = [
                r["error_m"] for r in open_loop if r["method"] == method and r["horizon_s"] == h
            ]
            for scenario in ("urban", "highway", "both"):
                these = (
                    errors
                    if scenario == "both"
                    else [
                        r["error_m"]
                        for r in open_loop
                        if r["method"] == method
                        and r["horizon_s"] == h
                        and r["scenario"] == scenario
                    ]
                )
                out.append(
                    {
                        "method": method,
                        "horizon_s": h,
                        "scenario": scenario,
                        "n": len(these),
                        "median_m": _pct(these, 50),
                        "p95_m": _pct(these, 95),
                    }
                )
    return out


def fallback_summary(fallback: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in fallback:
        groups.setdefault((r["label"], r["method"], r["detector"]), [])
        if r["error_m"] is not None:
            groups[(r["label"], r["method"], r["detector"])].append(r["error_m"])
    return [
        {
            "label": label,
            "method": method,
            "detector": detector,
            "n": sum(
                1
                for r in fallback
                if (r["label"], r["method"], r["detector"]) == (label, method, detector)
            ),
            "measured": len(errors),
            "median_m": _pct(errors, 50),
            "p95_m": _pct(errors, 95),
            "max_m": max(errors) if errors else None,
        }
        for (label, method, detector), errors in groups.items()
    ]


def _pairs(runs: Sequence[dict[str, Any]]) -> list[tuple[str, str]]:
    return list(dict.fromkeys((r["method"], r["detector"]) for r in runs))


def summarise(raw: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    return {
        "detection": detection_summary(raw["runs"]),
        "detection_both": detection_summary(raw["runs"], by_scenario=False),
        "false_alarms": false_alarm_summary(raw["runs"]),
        "open_loop": open_loop_summary(raw["open_loop"]),
        "fallback": fallback_summary(raw["fallback"]),
    }


# -- the report ---------------------------------------------------------------------------------


def number_or_dash(value: float | None, unit: str = "", digits: int = 1) -> str:
    """A figure for a Markdown table, or a dash where there is none."""
    return "—" if value is None else f"{value:.{digits}f}{unit}"


def _s(value: float | None, unit: str = " s", digits: int = 1) -> str:
    return number_or_dash(value, unit, digits)


def _who(method: str, detector: str) -> str:
    return f"{'I' if method == 'kinematic' else 'II'} ({method}), {detector}"


def summary_table(summary: dict[str, Any]) -> str:
    """One line per attack, pooled over both scenarios: rate, median and max delay per method and
    detector."""
    rows = summary["detection_both"]
    pairs = _pairs(rows)
    lines = [
        "| attack | " + " | ".join(_who(m, d) for m, d in pairs) + " |",
        "|---|" + "---|" * len(pairs),
    ]
    for label in dict.fromkeys(r["label"] for r in rows):
        cells = []
        for m, d in pairs:
            r = next(
                x for x in rows if x["label"] == label and x["method"] == m and x["detector"] == d
            )
            cells.append(
                f"{r['detected']}/{r['runs']}; {_s(r['median_delay_s'])} / {_s(r['max_delay_s'])}"
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(
    raw: dict[str, list[dict[str, Any]]],
    summary: dict[str, Any],
    *,
    command: str,
    seeds: int,
    duration_s: float,
    elapsed_s: float | None,
    profile: VehicleProfile,
    plots: Sequence[str] = (),
) -> str:
    drives = len({(r["scenario"], r["seed"], r["label"]) for r in raw["runs"]})
    out = [
        "# canspoofd scenario matrix",
        "",
        f"Made by `{command}`" + (f" in {elapsed_s:.0f} s." if elapsed_s is not None else "."),
        "",
        f"- {drives} simulated drives: urban and highway, {seeds} seed(s), {duration_s:g} s each, "
        f"every attack from {ONSET_S:g} s to the end (dropouts: their length). The paper's turn is "
        "urban only: a highway has no intersections; it starts at the first intersection after the "
        "onset.",
        f"- Each seed is a car whose profile ({profile.name}) is slightly wrong: true steering "
        f"ratio within +-{RATIO_ERROR:.0%} of {profile.steering_ratio:g}, steering offset within "
        f"+-{OFFSET_ERROR_DEG:g} deg, speed scale within +-{SPEED_SCALE_ERROR:.0%}; sensor noise "
        "and DBC quantisation as the simulator has them. Every method and detector runs on every "
        "drive.",
        "- Detection delay: from the onset to `spoofing_detected`. False alarms: alarms before the "
        "onset, or any on a clean or dropout drive.",
        "",
        "| seed | true steering ratio | steering offset | speed scale error |",
        "|---|---|---|---|",
    ]
    for seed in sorted({r["seed"] for r in raw["runs"]}):
        e = car_errors(seed, profile)
        out.append(
            f"| {seed} | {e['true_steering_ratio']:.3f} | "
            f"{e['true_steering_offset_deg']:+.2f} deg | {e['speed_scale_error']:+.2%} |"
        )
    out += [
        "",
        "## Summary (both scenarios)",
        "",
        "Detected / runs; median / max delay.",
        "",
        summary_table(summary),
        "",
        "## Detection, per attack",
        "",
    ]
    for kind in dict.fromkeys(r["attack"] for r in summary["detection"]):
        out += [
            f"### {kind}",
            "",
            "| attack | scenario | method | detector | detected | rate | median delay "
            "| max delay | false alarms before onset |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in (x for x in summary["detection"] if x["attack"] == kind):
            out.append(
                f"| {r['label']} | {r['scenario']} | {r['method']} | {r['detector']} | "
                f"{r['detected']}/{r['runs']} | {r['rate']:.0%} | {_s(r['median_delay_s'])} | "
                f"{_s(r['max_delay_s'])} | {r['false_alarms_before_onset']} |"
            )
        out.append("")
    out += [
        "## False alarms",
        "",
        "All clean time: the clean drives, the dropout drives and every attacked drive before its "
        "onset. An alarm on a dropout drive is raised when the fix comes back and the "
        "reconstruction has drifted.",
        "",
        "| method | detector | clean drives: alarms / hours | per hour "
        "| dropout drives: alarms / hours | per hour | all clean time: alarms / hours | per hour |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["false_alarms"]:
        cells = [
            f"{g['false_alarms']} / {g['hours']:.2f} h | {_s(g['per_hour'], '', 2)}"
            for g in (r["clean_drives"], r["dropout_drives"], r["all_clean_time"])
        ]
        out.append(f"| {r['method']} | {r['detector']} | " + " | ".join(cells) + " |")
    out += [
        "",
        "## Open-loop reconstruction error",
        "",
        f"On the clean drives, from every {OPEN_LOOP_EVERY_S:g} s after {OPEN_LOOP_FIRST_S:g} s: "
        "dead reckoning anchored on the truth, then CAN only with the (slightly wrong) profile; "
        "distance to the truth.",
        "",
        "| method | scenario | after | starts | median | p95 |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["open_loop"]:
        out.append(
            f"| {r['method']} | {r['scenario']} | {r['horizon_s']:g} s | {r['n']} | "
            f"{_s(r['median_m'], ' m', 2)} | {_s(r['p95_m'], ' m', 2)} |"
        )
    out += [
        "",
        "## Fallback error at the end of a dropout",
        "",
        "The engine's last reconstructed `position` before `gps_restored`, against the truth then.",
        "",
        "| dropout | method | detector | drives | median | p95 | max |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in summary["fallback"]:
        out.append(
            f"| {r['label']} | {r['method']} | {r['detector']} | {r['measured']}/{r['n']} | "
            f"{_s(r['median_m'], ' m', 2)} | {_s(r['p95_m'], ' m', 2)} | "
            f"{_s(r['max_m'], ' m', 2)} |"
        )
    if plots:
        out += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(out) + "\n"
