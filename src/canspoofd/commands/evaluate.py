"""canspoofd evaluate: the results table, on the bundled fixtures and the real drives if given."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canspoofd import data
from canspoofd.commands.common import can_plot
from canspoofd.commands.progress import Progress, counter
from canspoofd.core.engine import DETECTORS, METHODS
from canspoofd.errors import CanspoofdError
from canspoofd.evaluation.real_drives import REAL_DATA_ENV, real_cases, real_data_dir
from canspoofd.evaluation.scoring import (
    PAPER,
    Case,
    Fallback,
    Result,
    dropout_fallback,
    evaluate_case,
    fallback_table,
    fixture_cases,
    markdown_table,
)
from canspoofd.learn.commission import COMMISSIONINGS
from canspoofd.model.profile import load_profile

if TYPE_CHECKING:
    from canspoofd.evaluation.matrix import Scenario


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "evaluate",
        help="reconstruction error, detection delay and false alarms, side by side",
        description="Replay every bundled fixture, and the real drives of --real-data when "
        "given, with both methods and both detectors; write a Markdown table, JSON "
        "and one track plot per drive. With --matrix: the simulated "
        "scenario matrix instead.",
    )
    parser.add_argument(
        "--fixtures-dir",
        type=Path,
        default=None,
        help="folder of drives made by `canspoofd simulate` (default: the bundled drives)",
    )
    parser.add_argument(
        "--real-data",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder holding real/comma2k19_rav4_highway/ and real/openxc_ford_dearborn/ "
        f"(default ${REAL_DATA_ENV}; without either, no real drives)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="default out/results (out/matrix with --matrix)"
    )
    parser.add_argument("--no-plots", action="store_true")
    matrix = parser.add_argument_group("the scenario matrix (--matrix)")
    matrix.add_argument(
        "--matrix",
        action="store_true",
        help="instead: every attack on simulated urban and highway drives over --seeds seeds, "
        "every method and detector, with a slightly wrong profile per seed; writes "
        "matrix.md, matrix.json and plots to --out (default out/matrix)",
    )
    matrix.add_argument(
        "--seeds", type=int, default=5, help="matrix: seeds per scenario (default 5)"
    )
    matrix.add_argument(
        "--duration", type=float, default=240.0, help="matrix: seconds per drive (default 240)"
    )
    matrix.add_argument(
        "--quick", action="store_true", help="matrix: 1 seed, 150 s, a subset of the attacks"
    )
    matrix.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes: --matrix (default 2), --cross-drive (default: every core)",
    )
    cross = parser.add_argument_group("the cross-drive evaluation (--cross-drive)")
    cross.add_argument(
        "--cross-drive",
        action="store_true",
        help="instead: for each car of --real-data with several drives, commission the profile "
        "on each drive in turn and test it on the others, beside the spec-sheet profile; false "
        "alarms per hour and detection delays in and out of sample; writes cross_drive.md and "
        "cross_drive.json to --out (default out/cross_drive)",
    )
    cross.add_argument(
        "--onset-every",
        type=float,
        default=300.0,
        metavar="S",
        help="cross-drive: one attack onset per S seconds of each drive (default 300)",
    )
    cross.add_argument(
        "--commission-with",
        choices=COMMISSIONINGS,
        default="learner",
        help="cross-drive: how a drive commissions the profile: 'learner', the online learner "
        "and the noise figures, as `canspoofd commission` (default); 'calibrate', as "
        "`canspoofd calibrate`",
    )
    parser.set_defaults(func=run, out=None)


def run(args: argparse.Namespace) -> int:
    if args.matrix and args.cross_drive:
        raise CanspoofdError("--matrix and --cross-drive are two evaluations: choose one")
    if args.matrix:
        return run_matrix(args)
    if args.cross_drive:
        return run_cross_drive(args)
    args.out = args.out or Path("out/results")
    fixtures = data.fixtures_dir() if args.fixtures_dir is None else args.fixtures_dir
    real_data = real_data_dir(args.real_data)
    cases = fixture_cases(fixtures)
    cases.extend(real_cases(real_data, args.out / "real", log=lambda m: print(m, file=sys.stderr)))
    if not cases:
        raise CanspoofdError(
            f"nothing to evaluate: no drives in {fixtures}"
            + (f" nor under {real_data}" if real_data is not None else "")
            + "; pass --fixtures-dir DIR (drives made by `canspoofd simulate`) "
            f"or --real-data DIR (or set ${REAL_DATA_ENV})"
        )
    plots = not args.no_plots and can_plot("plots")
    results, fallbacks = evaluate_cases(cases, args.out / "plots" if plots else None)
    args.out.mkdir(parents=True, exist_ok=True)
    table = cases_report(results, fallbacks)
    (args.out / "results.md").write_text(
        "# canspoofd results\n\nMade by `canspoofd evaluate`.\n\n" + table + "\n"
    )
    (args.out / "results.json").write_text(
        json.dumps(
            {
                "paper": PAPER,
                "results": [asdict(r) for r in results],
                "fallback": [asdict(f) for f in fallbacks],
            },
            indent=1,
        )
    )
    print(table)
    print(f"\nwrote {args.out / 'results.md'}, {args.out / 'results.json'}", file=sys.stderr)
    return 0


def evaluate_cases(cases: list[Case], plots: Path | None) -> tuple[list[Result], list[Fallback]]:
    """Every case under every method and detector, and 30 s dropouts cut into the real drives."""
    runs = len(METHODS) * len(DETECTORS)
    dropouts = [case for case in cases if case.dropouts]
    results = []
    fallbacks = []
    with Progress("evaluate", total=(len(cases) + len(dropouts)) * runs, unit="run") as bar:
        for case in cases:
            for method in METHODS:
                for detector in DETECTORS:
                    result, engine, events = evaluate_case(case, method, detector)
                    results.append(result)
                    bar.advance(postfix=f"{case.name}, {method}, {detector}")
                    if plots is not None and engine.trace:
                        from canspoofd.evaluation.plot import plot_track

                        plot_track(
                            engine.trace,
                            events,
                            plots / f"{case.name}_{method}_{detector}.png",
                            title=f"{case.name}: {case.attack}, {method}, {detector} detector",
                            threshold_m=engine.detector.threshold_m,
                            attack_start=case.attack_start,
                            start_time=case.drive.samples[0].time if case.drive.samples else None,
                        )
        for case in dropouts:
            for method in METHODS:
                for detector in DETECTORS:
                    fallbacks.append(dropout_fallback(case, method, detector))
                    bar.advance(postfix=f"{case.name}, 30 s dropouts, {method}, {detector}")
    return results, fallbacks


def cases_report(results: list[Result], fallbacks: list[Fallback]) -> str:
    table = markdown_table(results)
    if fallbacks:
        table += (
            "\n\nFallback: 30 s GPS dropouts cut into the real drives every 5 s (from 15 s in); "
            "the last reconstructed position before GPS is back, against the real fixes "
            "withheld.\n\n" + fallback_table(fallbacks)
        )
    return table


def run_matrix(args: argparse.Namespace) -> int:
    from canspoofd.evaluation import matrix as matrix

    if args.quick:
        args.seeds, args.duration = 1, 150.0
    if args.seeds < 1 or args.duration < matrix.ONSET_S + 30.0:
        raise CanspoofdError(
            f"--matrix needs --seeds >= 1 and --duration >= {matrix.ONSET_S + 30.0:g} s"
        )
    out = args.out or Path("out/matrix")
    real_data = real_data_dir(args.real_data)
    plots = not args.no_plots and can_plot("plots")
    command = shlex.join(
        [
            "canspoofd",
            "evaluate",
            "--matrix",
            *(
                ["--quick"]
                if args.quick
                else ["--seeds", str(args.seeds), "--duration", f"{args.duration:g}"]
            ),
            "--out",
            str(out),
        ]
    )
    items = matrix.scenarios(args.seeds, args.duration, quick=args.quick)
    began = time.monotonic()
    with Progress("matrix", total=len(items), unit="drive") as bar:
        count = counter(bar)
        raw = matrix.run_matrix(
            items,
            workers=args.workers or 2,
            on_done=lambda n, total, sc: count(
                n, total, f"{sc.scenario} seed {sc.seed}: {sc.label}"
            ),
        )
    summary = matrix.summarise(raw)
    real = real_cases(real_data, out / "real", log=lambda m: print(m, file=sys.stderr))
    real_results, real_fallbacks = evaluate_cases(real, None)
    elapsed = time.monotonic() - began
    plot_files = write_matrix_plots(raw, items, out) if plots else []
    out.mkdir(parents=True, exist_ok=True)
    profile = load_profile(data.profile_path())
    (out / "matrix.md").write_text(
        matrix.markdown_report(
            raw,
            summary,
            command=command,
            seeds=args.seeds,
            duration_s=args.duration,
            elapsed_s=elapsed,
            profile=profile,
            plots=plot_files,
        )
        + (
            "\n## The real drives\n\nThe same detectors and methods on the drives in "
            f"`{real_data}` (`canspoofd evaluate` without `--matrix` adds the "
            "fixtures).\n\n" + cases_report(real_results, real_fallbacks) + "\n"
            if real
            else ""
        )
    )
    extra = {
        "real": [asdict(r) for r in real_results],
        "real_fallback": [asdict(f) for f in real_fallbacks],
    }
    (out / "matrix.json").write_text(
        json.dumps(matrix_json(raw, summary, command, args, extra), indent=1) + "\n"
    )
    print(matrix.summary_table(summary))
    wrote = f"wrote {out / 'matrix.md'}, {out / 'matrix.json'}"
    print(f"\n{len(items)} drives in {elapsed:.0f} s; {wrote}", file=sys.stderr)
    return 0


def matrix_json(
    raw: dict[str, list[dict[str, Any]]],
    summary: dict[str, Any],
    command: str,
    args: argparse.Namespace,
    extra: dict[str, list[dict[str, Any]]],
) -> dict[str, Any]:
    """Everything but the run time, so two runs of the same command give the same file."""
    return {
        "command": command,
        "seeds": args.seeds,
        "duration_s": args.duration,
        "quick": args.quick,
        "summary": summary,
        **raw,
        **extra,
    }


def write_matrix_plots(
    raw: dict[str, list[dict[str, Any]]], items: list[Scenario], out: Path
) -> list[str]:
    from canspoofd.core.engine import DEFAULT_DETECTOR
    from canspoofd.evaluation import matrix as matrix
    from canspoofd.evaluation.plot import plot_delay_vs_drift, plot_error_vs_outage, plot_track

    sc = next(s for s in items if s.kind == "turn")
    method, detector = METHODS[0], DEFAULT_DETECTOR
    trace, events, threshold, onset, start = matrix.example(sc, method, detector)
    plot_track(
        trace,
        events,
        out / "example_turn.png",
        title=f"{sc.scenario} seed {sc.seed}: the paper's turn, {method}, {detector} detector",
        threshold_m=threshold,
        attack_start=onset,
        start_time=start,
    )
    plot_delay_vs_drift(raw["runs"], out / "delay_vs_drift.png")
    plot_error_vs_outage(raw["open_loop"], raw["fallback"], out / "error_vs_outage.png")
    return ["example_turn.png", "delay_vs_drift.png", "error_vs_outage.png"]


def run_cross_drive(args: argparse.Namespace) -> int:
    from canspoofd.evaluation import cross_drive as cd

    real_data = real_data_dir(args.real_data)
    if real_data is None:
        raise CanspoofdError(
            "--cross-drive needs real drives: pass --real-data DIR (a folder holding "
            f"real/<car>/ with a profile and two or more drive folders) or set ${REAL_DATA_ENV}"
        )
    if args.onset_every <= 0:
        raise CanspoofdError(f"--onset-every must be positive, got {args.onset_every:g}")
    out = args.out or Path("out/cross_drive")
    settings = cd.Settings(every_s=args.onset_every, commissioning=args.commission_with)
    workers = args.workers or cd.default_workers()
    command = shlex.join(
        [
            "canspoofd",
            "evaluate",
            "--cross-drive",
            "--real-data",
            str(args.real_data if args.real_data is not None else real_data),
            *(["--onset-every", f"{args.onset_every:g}"] if args.onset_every != 300.0 else []),
            *(
                ["--commission-with", args.commission_with]
                if args.commission_with != "learner"
                else []
            ),
            "--out",
            str(out),
        ]
    )
    folders, left_out = cd.find_cars(real_data)
    if not folders:
        raise CanspoofdError(
            f"no car with two or more drives under {real_data / 'real'}: a car is a folder "
            "holding one profile (*.toml) and drive folders, each with can0.log[.gz] and "
            "gps.nmea[.gz]"
        )
    began = time.monotonic()

    def say(message: str) -> None:
        print(message, file=sys.stderr)

    cars = [cd.load_car(folder, log=say) for folder in folders]
    with Progress("cross-drive", total=None, unit="run") as bar:
        reports = cd.cross_drive(cars, settings, workers=workers, on_done=counter(bar))
    elapsed = time.monotonic() - began
    out.mkdir(parents=True, exist_ok=True)
    text = cd.markdown_report(
        reports, command=command, settings=settings, left_out=left_out, elapsed_s=elapsed
    )
    (out / "cross_drive.md").write_text(text + "\n")
    body = cd.report_json(reports, command=command, settings=settings, left_out=left_out)
    (out / "cross_drive.json").write_text(json.dumps(body, indent=1) + "\n")
    print(text)
    say(f"\n{elapsed:.0f} s; wrote {out / 'cross_drive.md'}, {out / 'cross_drive.json'}")
    return 0
