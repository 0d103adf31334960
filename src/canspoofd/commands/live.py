"""The live daemon's options: `canspoofd --iface vcan0 --gps /dev/ttyUSB0`."""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
from pathlib import Path

from canspoofd.commands.common import (
    add_core_options,
    add_fleet_options,
    mqtt_config_from_args,
    resolve_profile,
    vehicle_id_from_args,
)
from canspoofd.errors import CanspoofdError, SourceError
from canspoofd.live.daemon import DEFAULT_ALERT_SOCKET, DaemonConfig, route_library_logs, run_daemon
from canspoofd.log import configure, get_logger
from canspoofd.model.profile import DEFAULT_PROFILE_PATH
from canspoofd.sinks.alert_socket import DEFAULT_MAX_CLIENTS
from canspoofd.sinks.metrics import DEFAULT_HOST, DEFAULT_PERIOD_S


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("live daemon")
    group.add_argument("--iface", help="SocketCAN interface, e.g. can0 or vcan0")
    group.add_argument(
        "--gps",
        help="GPS serial port (e.g. /dev/ttyUSB0), gpsd://HOST:PORT (gpsd:// is localhost:2947) "
        "or an NMEA file",
    )
    group.add_argument(
        "--can-interface",
        default="socketcan",
        help="python-can interface type (default socketcan; 'virtual' for tests)",
    )
    group.add_argument(
        "--gps-baud", type=int, default=9600, help="GPS serial baud rate (default 9600)"
    )
    group.add_argument(
        "--alert-socket",
        default=str(DEFAULT_ALERT_SOCKET),
        help=f"Unix socket streaming events as JSON lines (default {DEFAULT_ALERT_SOCKET}; "
        "'none' to disable)",
    )
    group.add_argument(
        "--max-alert-clients",
        type=int,
        default=DEFAULT_MAX_CLIENTS,
        metavar="N",
        help=f"alert-socket clients served at once (default {DEFAULT_MAX_CLIENTS}); more are "
        "refused and counted, and fewer if the descriptor limit (LimitNOFILE=) leaves "
        "less room",
    )
    group.add_argument(
        "--events",
        default=None,
        metavar="PATH",
        help="also append events as JSON lines to this file",
    )
    group.add_argument(
        "--nmea-out",
        default=None,
        metavar="PATH",
        help="publish a trusted NMEA stream for gpsd or a nav app: the receiver's sentences "
        "while GPS is trusted, dead-reckoned RMC (mode E) otherwise. PATH becomes "
        "a symlink to a new pty, or is written to if it is an existing FIFO",
    )
    group.add_argument(
        "--state-dir",
        default=os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None,
        metavar="DIR",
        help="learn steering ratio, offset and speed scale online while GPS is trusted, and keep "
        "them in DIR across restarts (default: $STATE_DIRECTORY, which systemd's "
        "StateDirectory= sets; without either, nothing is learned)",
    )
    add_core_options(parser, profile_default=str(DEFAULT_PROFILE_PATH))
    add_fleet_options(parser)
    group.add_argument(
        "--metrics-period",
        type=float,
        default=DEFAULT_PERIOD_S,
        metavar="S",
        help=f"how often --metrics-file is rewritten (default {DEFAULT_PERIOD_S:g} s)",
    )
    group.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the metrics over HTTP, GET /metrics, on --metrics-host (default "
        f"{DEFAULT_HOST}); under systemd, canspoofd bridge serves them (the detector's unit "
        "has no AF_INET)",
    )
    group.add_argument(
        "--metrics-host",
        default=DEFAULT_HOST,
        metavar="ADDR",
        help=f"the address --metrics-port binds (default {DEFAULT_HOST}: this machine only)",
    )


def config_from_args(args: argparse.Namespace) -> DaemonConfig:
    if not args.iface or not args.gps:
        raise SourceError(
            "the live daemon needs --iface (e.g. can0) and --gps (e.g. /dev/ttyUSB0), "
            "or a subcommand (canspoofd --help)"
        )
    if args.gps_baud <= 0:
        raise SourceError(f"--gps-baud must be positive, got {args.gps_baud}")
    if args.max_alert_clients <= 0:
        raise SourceError(
            f"--max-alert-clients must be positive, got {args.max_alert_clients} "
            "(--alert-socket none turns the socket off)"
        )
    if not (math.isfinite(args.metrics_period) and args.metrics_period > 0.0):
        raise SourceError(f"--metrics-period must be positive seconds, got {args.metrics_period}")
    if args.metrics_port is not None and not 0 <= args.metrics_port <= 65535:
        raise SourceError(f"--metrics-port must be 0-65535, got {args.metrics_port}")
    mqtt = mqtt_config_from_args(args)
    profile = resolve_profile(args)
    socket = None if args.alert_socket.lower() in ("", "none", "off") else Path(args.alert_socket)
    nmea_out = (
        None if (args.nmea_out or "none").lower() in ("", "none", "off") else Path(args.nmea_out)
    )
    return DaemonConfig(
        profile=profile,
        iface=args.iface,
        gps=args.gps,
        can_interface=args.can_interface,
        gps_baud=args.gps_baud,
        alert_socket=socket,
        max_alert_clients=args.max_alert_clients,
        events_path=Path(args.events) if args.events else None,
        method=args.method,
        detector=args.detector,
        threshold_m=args.threshold_m,
        consecutive=args.consecutive,
        positions=args.positions,
        nmea_out=nmea_out,
        state_dir=Path(args.state_dir) if args.state_dir else None,
        mqtt=mqtt,
        mqtt_flush_timeout_s=args.mqtt_flush_timeout,
        vehicle_id=mqtt.vehicle_id if mqtt is not None else vehicle_id_from_args(args),
        metrics_file=Path(args.metrics_file) if args.metrics_file else None,
        metrics_period_s=args.metrics_period,
        metrics_port=args.metrics_port,
        metrics_host=args.metrics_host,
    )


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # profile and option errors: one line, before any logging
    # Live logs are JSON lines on stdout: journald stores them as they are.
    configure(json=True, stream=sys.stdout)
    route_library_logs()
    log = get_logger("daemon")
    try:
        summary = asyncio.run(run_daemon(config, handle_signals=True))
    except CanspoofdError:
        raise  # cli.main prints it as one line, exit status 2
    except Exception as exc:
        log.exception("daemon_failed", error=repr(exc))
        return 1
    log.info("stopped", bad_inputs=summary.counts.get("bad_inputs", 0))
    return 0
