"""canspoofd bridge: the daemon's alert socket to an MQTT broker, in a process of its own."""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from collections.abc import Mapping
from pathlib import Path

from canspoofd.commands.common import add_fleet_options, mqtt_config_from_args
from canspoofd.errors import SourceError
from canspoofd.live.bridge import Bridge, BridgeConfig
from canspoofd.live.daemon import DEFAULT_ALERT_SOCKET, route_library_logs
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.log import configure
from canspoofd.sinks.metrics import DEFAULT_HOST

# The name LoadCredential= gives the --mqtt-auth file (systemd/canspoofd-bridge.service).
CREDENTIAL = "mqtt.toml"


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "bridge",
        help="publish the live daemon's events to MQTT from a process of its own",
        description="Read the live daemon's alert socket and publish every event to MQTT "
        "(PREFIX/VEHICLE_ID/events, the latest state retained on PREFIX/VEHICLE_ID/state), "
        "reconnecting to the daemon and to the broker with backoff; optionally serve the "
        "daemon's --metrics-file over HTTP. The detector itself then needs no network socket "
        "(systemd/canspoofd-bridge.service). Without --mqtt-auth, the credentials are "
        "$CREDENTIALS_DIRECTORY/mqtt.toml if the unit's LoadCredential= provides it. Needs "
        "pip install 'canspoofd[mqtt]'.",
    )
    parser.add_argument(
        "--alert-socket",
        default=str(DEFAULT_ALERT_SOCKET),
        metavar="PATH",
        help=f"the daemon's alert socket (default {DEFAULT_ALERT_SOCKET})",
    )
    add_fleet_options(parser, metrics_file=False)
    group = parser.add_argument_group("metrics over HTTP")
    group.add_argument(
        "--metrics-file",
        default=None,
        metavar="PATH",
        help="the daemon's --metrics-file, served as it stands at each request",
    )
    group.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        metavar="PORT",
        help="serve --metrics-file over HTTP, GET /metrics, on --metrics-host",
    )
    group.add_argument(
        "--metrics-host",
        default=DEFAULT_HOST,
        metavar="ADDR",
        help=f"the address --metrics-port binds (default {DEFAULT_HOST}: this machine only)",
    )
    parser.set_defaults(func=run)


def credential_auth_file(environ: Mapping[str, str]) -> str | None:
    """``$CREDENTIALS_DIRECTORY/mqtt.toml`` if it is there: the unit's ``LoadCredential=`` hands
    the service a copy only it can read of a file that stays root's alone (mode 0600)."""
    directory = environ.get("CREDENTIALS_DIRECTORY")
    if not directory:
        return None
    path = Path(directory) / CREDENTIAL
    return str(path) if path.is_file() else None


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    if not args.mqtt:
        raise SourceError(
            "canspoofd bridge needs --mqtt URL (mqtt://HOST[:PORT][/PREFIX], or mqtts:// for TLS)"
        )
    if args.metrics_port is not None and not 0 <= args.metrics_port <= 65535:
        raise SourceError(f"--metrics-port must be 0-65535, got {args.metrics_port}")
    if (args.metrics_port is None) != (args.metrics_file is None):
        raise SourceError(
            "the bridge serves the daemon's metrics with both --metrics-file PATH (the file the "
            "daemon writes) and --metrics-port PORT, or neither"
        )
    if not args.mqtt_auth:
        args.mqtt_auth = credential_auth_file(os.environ)
    mqtt = mqtt_config_from_args(args)
    assert mqtt is not None  # --mqtt was given
    return BridgeConfig(
        mqtt=mqtt,
        alert_socket=Path(args.alert_socket),
        flush_timeout_s=args.mqtt_flush_timeout,
        metrics_file=Path(args.metrics_file) if args.metrics_file else None,
        metrics_port=args.metrics_port,
        metrics_host=args.metrics_host,
    )


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # option errors: one line, before any logging
    # JSON lines on stdout, as the daemon's: journald stores them as they are.
    configure(json=True, stream=sys.stdout)
    route_library_logs()
    bridge = Bridge(config)  # aiomqtt missing, bad TLS files: one line on stderr, as above
    notifier = SdNotifier.from_env()
    try:
        asyncio.run(
            bridge.serve(
                asyncio.Event(),
                handle_signals=True,
                on_ready=notifier.ready,
                on_status=notifier.status,
            )
        )
    finally:
        notifier.close()
    return 1 if bridge.failed else 0
