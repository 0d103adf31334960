"""Argument parsing only. With no subcommand, canspoofd runs the live daemon.

Each subcommand lives in its own module under ``commands/`` and adds its own
parser (the cantools layout).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from canspoofd import __version__
from canspoofd.commands import COMMANDS, live
from canspoofd.errors import CanspoofdError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="canspoofd",
        description="Detect GPS spoofing by checking GNSS fixes against dead reckoning from CAN "
        "speed and steering. With no subcommand: run the live daemon.",
    )
    parser.add_argument("--version", action="version", version=f"canspoofd {__version__}")
    live.add_arguments(parser)
    parser.set_defaults(func=live.run)
    sub = parser.add_subparsers(title="subcommands", metavar="COMMAND")
    for module in COMMANDS:
        module.add_subparser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CanspoofdError as exc:
        print(f"canspoofd: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `canspoofd replay ... | head`
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
