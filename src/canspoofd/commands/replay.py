"""canspoofd replay: a CAN log and an NMEA file through the live pipeline's core."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping

from canspoofd.commands.common import add_core_options, make_engine, open_output
from canspoofd.log import RejectLogger, configure, get_logger
from canspoofd.model.events import Summary
from canspoofd.offline.replay import replay

# Exit status of a replay that ran but had nothing to test: no GPS fix, or no speed or steering.
NOTHING_TESTED = 1
# Summary counts under a source's prefix that are not rejections of an input.
NOT_REJECTIONS = frozenset(
    {"nmea_sentences", "gps_lost", "can_clock_steps", "can_gaps", "can_outages"}
)


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "replay",
        help="replay a candump log and an NMEA file",
        description="Run a recorded drive through the detector, as fast as the CPU allows. "
        f"Exits {NOTHING_TESTED} when the drive had nothing to test (no GPS fix, or no speed or "
        "steering sample from the CAN log).",
    )
    parser.add_argument(
        "--can",
        required=True,
        help="CAN log: candump -L .log (or .log.gz), or any python-can format",
    )
    parser.add_argument("--gps", required=True, help="NMEA file (RMC + GGA)")
    add_core_options(parser)
    parser.add_argument(
        "--events", default="-", help="where to write JSON-lines events ('-' = stdout)"
    )
    parser.add_argument(
        "--quiet", action="store_true", help="no progress or per-input warnings on stderr"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    configure(json=False, stream=sys.stderr)
    log = get_logger("replay")
    engine = make_engine(
        args,
        mode="replay",
        on_reject=None if args.quiet else RejectLogger(log, quiet=("can_unknown_id",)),
    )
    progress = None if args.quiet else (lambda t: log.info("progress", log_time=round(t, 1)))
    counts: dict[str, int] = {}
    with open_output(args.events) as out:
        for event in replay(engine, args.can, args.gps, progress=progress):
            if out is not None:
                out.write(event.to_json() + "\n")
            if isinstance(event, Summary):
                counts = event.counts
                if not args.quiet:
                    log.info("summary", **counts)
    problems = nothing_tested(counts, can_log=args.can, nmea_file=args.gps)
    for problem in problems:
        log.warning(problem)
    return NOTHING_TESTED if problems else 0


def nothing_tested(counts: Mapping[str, int], *, can_log: str, nmea_file: str) -> list[str]:
    """What kept a replay from testing anything, one sentence each, from the summary's counts."""
    problems: list[str] = []
    if not counts.get("fixes"):
        lines = counts.get("nmea_sentences", 0)
        refused = _reasons(counts, "gps_")
        if not lines:
            problems.append(f"no GPS fix in {nmea_file}: it holds no lines")
        elif refused:
            problems.append(
                f"no GPS fix from {nmea_file} was accepted: every fix was refused ({refused}); "
                f"are {nmea_file} and {can_log} from the same drive?"
            )
        else:
            why = _reasons(counts, "nmea_")
            problems.append(
                f"no GPS fix in {nmea_file}: {lines} lines, none a valid RMC/GGA with a fix"
                + (f" ({why})" if why else "")
                + "; is it NMEA at the right baud?"
            )
    missing = [kind for kind in ("speed", "steering") if not counts.get(f"{kind}_samples")]
    if missing:
        frames = counts.get("frames", 0)
        unknown = counts.get("can_unknown_id", 0)
        rejected = _reasons(counts, "can_", skip="can_unknown_id")
        problems.append(
            f"no {' or '.join(missing)} sample from {can_log}: {frames} frames"
            + (f", {unknown} with IDs the profile does not name" if unknown else "")
            + (f" ({rejected})" if rejected else "")
            + (
                "; do the profile's DBC and [can] messages fit this car?"
                if frames
                else "; is it a candump -L log, or a log python-can reads?"
            )
        )
    return problems


def _reasons(counts: Mapping[str, int], prefix: str, *, skip: str = "") -> str:
    """The three commonest rejections under ``prefix``, e.g. '173 parse_error, 2 checksum'."""
    found = sorted(
        (-n, key.removeprefix(prefix))
        for key, n in counts.items()
        if key.startswith(prefix)
        and key != skip
        and n
        and key not in NOT_REJECTIONS
        and not key.startswith("nmea_consumed_")
    )
    return ", ".join(f"{-negative} {reason}" for negative, reason in found[:3])
