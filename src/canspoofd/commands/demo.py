"""canspoofd demo: replay a bundled attacked drive, print the alerts, plot the tracks."""

from __future__ import annotations

import argparse
from pathlib import Path

from canspoofd.commands.common import can_plot
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import DEFAULT_DETECTOR, DETECTORS, METHODS, Engine
from canspoofd.core.paper.detector import PaperDetector
from canspoofd.data import DEMO_FIXTURE, find_fixture
from canspoofd.log import configure
from canspoofd.model.events import Position, Summary
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import replay
from canspoofd.sinks.human import format_event


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "demo",
        help="replay a bundled attacked drive and plot it",
        description="Replay a bundled drive through the full pipeline, print human-readable "
        "alerts and a summary, and write a PNG plot (with the 'plot' extra: matplotlib).",
    )
    parser.add_argument(
        "--fixture", default=DEMO_FIXTURE, help=f"fixture name (default {DEMO_FIXTURE})"
    )
    parser.add_argument(
        "--fixtures-dir",
        type=Path,
        default=None,
        help="folder of drives made by `canspoofd simulate` (default: the bundled drives)",
    )
    parser.add_argument("--method", choices=METHODS, default="kinematic")
    parser.add_argument("--detector", choices=DETECTORS, default=DEFAULT_DETECTOR)
    parser.add_argument("--out", type=Path, default=Path("out/demo.png"), help="the PNG plot")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    configure(json=False)
    fixture = find_fixture(args.fixture, args.fixtures_dir)
    plot = can_plot("plot")
    profile = load_profile(fixture.profile_path)
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        method=args.method,
        detector_name=args.detector,
        record_trace=True,
    )
    detector = engine.detector
    rule = (
        f"the paper's detector ({detector.threshold_m:g} m, {detector.consecutive} fixes in a row)"
        if isinstance(detector, PaperDetector)
        else "the consistency detector (chi-square gates on the estimator, 1e-7 per test and fix)"
    )
    onset = ""
    if fixture.attack_start is not None:
        drive_start = float(fixture.meta.get("start_time", fixture.attack_start))
        onset = f", starting {fixture.attack_start - drive_start:.0f} s in"
    method = "I" if args.method == "kinematic" else "II"
    print(
        f"canspoofd demo: {fixture.name} ({fixture.attack} attack{onset}), Method {method}, {rule}"
    )
    events = []
    start = None
    for event in replay(engine, fixture.can_log, fixture.nmea):
        start = event.time if start is None else start
        if not isinstance(event, Position):
            events.append(event)
            print(format_event(event, start_time=start))
        if isinstance(event, Summary) and fixture.attack_start is not None:
            detected = [
                e
                for e in events
                if e.kind == "spoofing_detected" and e.time >= fixture.attack_start
            ]
            if detected:
                delay_s = detected[0].time - fixture.attack_start
                print(f"detected {delay_s:.1f} s after the attack began")
            else:
                print("the attack was NOT detected")
    if not plot:
        return 0
    from canspoofd.evaluation.plot import plot_track

    out = plot_track(
        engine.trace,
        events,
        args.out,
        title=f"canspoofd demo: {fixture.name}, {args.method}, {args.detector}",
        threshold_m=engine.detector.threshold_m,
        attack_start=fixture.attack_start,
        start_time=start,
    )
    print(f"plot: {out}")
    return 0
