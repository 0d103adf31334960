"""canspoofd evaluate: the results table, on the bundled fixtures and the real drives when present."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from canspoofd.engine import METHODS
from canspoofd.evaluation import PAPER, Case, evaluate_case, markdown_table
from canspoofd.fixtures import DEFAULT_DIR, list_fixtures
from canspoofd.profile import load_profile
from canspoofd.real_drives import DEFAULT_SHARED_DATA, real_cases
from canspoofd.replay import load_drive


def add_subparser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("evaluate", help="reconstruction error, detection delay and false alarms, side by side",
                            description="Replay every bundled fixture, and the real drives in the shared data "
                                        "folder when present, with both methods; write a Markdown table, JSON "
                                        "and one track plot per drive.")
    parser.add_argument("--fixtures-dir", type=Path, default=DEFAULT_DIR)
    parser.add_argument("--shared-data", type=Path, default=DEFAULT_SHARED_DATA,
                        help=f"folder with real/ and dbc/ (default {DEFAULT_SHARED_DATA}); skipped when absent")
    parser.add_argument("--out", type=Path, default=Path("out/results"))
    parser.add_argument("--no-plots", action="store_true")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cases: list[Case] = []
    for fixture in list_fixtures(args.fixtures_dir):
        profile = load_profile(fixture.profile_path)
        cases.append(Case(fixture.name, profile, load_drive(profile, fixture.can_log, fixture.nmea),
                          fixture.attack, fixture.attack_start))
    cases.extend(real_cases(args.shared_data, args.out / "real", log=lambda m: print(m, file=sys.stderr)))
    results = []
    for n, case in enumerate(cases, 1):
        for method in METHODS:
            print(f"[{n}/{len(cases)}] {case.name} ({case.source}, {case.attack}), {method}", file=sys.stderr)
            result, engine, events = evaluate_case(case, method)
            results.append(result)
            if not args.no_plots and engine.trace:
                from canspoofd.plot import plot_track

                plot_track(engine.trace, events, args.out / "plots" / f"{case.name}_{method}.png",
                           title=f"{case.name}: {case.attack}, {method}, paper detector",
                           threshold_m=engine.detector.threshold_m, attack_start=case.attack_start,
                           start_time=case.drive.samples[0].time if case.drive.samples else None)
    args.out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results)
    (args.out / "results.md").write_text("# canspoofd results\n\nMade by `canspoofd evaluate`.\n\n" + table + "\n")
    (args.out / "results.json").write_text(json.dumps({"paper": PAPER, "results": [asdict(r) for r in results]},
                                                      indent=1))
    print(table)
    print(f"\nwrote {args.out / 'results.md'}, {args.out / 'results.json'}", file=sys.stderr)
    return 0
