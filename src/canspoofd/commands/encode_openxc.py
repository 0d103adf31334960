"""canspoofd encode-openxc: an OpenXC trace to a candump log and an NMEA file."""

from __future__ import annotations

import argparse

from canspoofd import data
from canspoofd.errors import SourceError
from canspoofd.model.profile import load_profile
from canspoofd.offline.openxc import encode, read_trace, write_encoded

DEFAULT_PROFILE = "ford_openxc.toml"


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "encode-openxc",
        help="turn an OpenXC trace into a candump log + NMEA file",
        description='Encode an OpenXC trace (lines \'UNIX_TS: {"name": ..., "value": ...}\') into '
        "PREFIX.log (vehicle_speed and steering_wheel_angle as the profile's CAN frames, at "
        "their measured times) and PREFIX.nmea (RMC+GGA per latitude/longitude pair). "
        "Malformed lines are counted and reported, never fatal.",
    )
    parser.add_argument("trace", metavar="TRACE", help="OpenXC trace file")
    parser.add_argument(
        "--out", required=True, metavar="PREFIX", help="output prefix: PREFIX.log and PREFIX.nmea"
    )
    parser.add_argument(
        "--profile",
        default=None,
        help="profile naming the messages and the steering sign "
        f"(default: the bundled {DEFAULT_PROFILE})",
    )
    parser.add_argument(
        "--interface", default="vcan0", help="interface name written in the log (default vcan0)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile = load_profile(
        data.profile_path(DEFAULT_PROFILE) if args.profile is None else args.profile
    )
    try:
        trace = read_trace(args.trace)
    except OSError as exc:
        raise SourceError(f"cannot read OpenXC trace {args.trace}: {exc.strerror}") from None
    drive = encode(trace, profile, interface=args.interface)
    log, nmea = write_encoded(drive, args.out)
    ignored = sum(trace.ignored.values())
    notes = [f"{trace.malformed} malformed lines"]
    if trace.malformed:
        notes[0] += (
            " ("
            + ", ".join(f"{n} {why}" for why, n in trace.malformed_reasons.most_common())
            + "; first at line "
            + ", ".join(str(n) for n in trace.malformed_examples)
            + ")"
        )
    if trace.unpaired_positions:
        notes.append(f"{trace.unpaired_positions} latitude/longitude lines without their pair")
    if drive.duplicate_epochs:
        notes.append(f"{drive.duplicate_epochs} fixes dropped on a repeated centisecond")
    print(
        f"wrote {log} ({drive.speed_frames} speed + {drive.steering_frames} steering frames), "
        f"{nmea} ({drive.epochs} fixes); {', '.join(notes)}; {ignored} other measurements ignored"
    )
    return 0
