"""The live daemon's options: `canspoofd --iface vcan0 --gps /dev/ttyUSB0`."""

from __future__ import annotations

import argparse

from canspoofd.commands.common import add_core_options
from canspoofd.profile import DEFAULT_PROFILE_PATH


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("live daemon")
    group.add_argument("--iface", help="SocketCAN interface, e.g. can0 or vcan0")
    group.add_argument("--gps", help="GPS serial port (e.g. /dev/ttyUSB0) or an NMEA file")
    add_core_options(parser, profile_default=str(DEFAULT_PROFILE_PATH))


def run(args: argparse.Namespace) -> int:
    raise NotImplementedError("live daemon: in progress")
