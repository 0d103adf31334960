"""canspoofd replay: a CAN log and an NMEA file through the live pipeline's core."""

from __future__ import annotations

import argparse
import sys

from canspoofd.commands.common import add_core_options, make_engine, open_output
from canspoofd.log import RejectLogger, configure, get_logger
from canspoofd.model.events import Summary
from canspoofd.offline.replay import replay


def add_subparser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "replay",
        help="replay a candump log and an NMEA file",
        description="Run a recorded drive through the detector, as fast as the CPU allows.",
    )
    parser.add_argument(
        "--can", required=True, help="CAN log: candump -L .log, or any python-can format"
    )
    parser.add_argument("--gps", required=True, help="NMEA file (RMC + GGA)")
    add_core_options(parser)
    parser.add_argument(
        "--events", default="-", help="where to write JSON-lines events ('-' = stdout)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress or warnings on stderr")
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
    with open_output(args.events) as out:
        for event in replay(engine, args.can, args.gps, progress=progress):
            if out is not None:
                out.write(event.to_json() + "\n")
            if isinstance(event, Summary) and not args.quiet:
                log.info("summary", **event.counts)
    return 0
