"""Options and set-up shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import DEFAULT_DETECTOR, DETECTORS, METHODS, Engine, Mode, RejectHook
from canspoofd.errors import ProfileError, SourceError
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.sinks.mqtt import (
    DEFAULT_FLUSH_TIMEOUT_S,
    DEFAULT_QUEUE_SIZE,
    MqttAuth,
    MqttConfig,
    check_vehicle_id,
    default_vehicle_id,
    load_mqtt_auth,
    parse_mqtt_url,
)


def add_core_options(
    parser: argparse.ArgumentParser, *, profile_default: str | None = None
) -> None:
    parser.add_argument(
        "--profile",
        default=None,
        help="vehicle profile TOML"
        + (f" (default {profile_default})" if profile_default else "")
        + "; with --vehicle, its keys override the preset's",
    )
    parser.add_argument(
        "--vehicle",
        default=None,
        metavar="PLATFORM",
        help="build the profile from opendbc's DBC and CarSpecs for this platform, e.g. "
        "TOYOTA_RAV4 (canspoofd vehicles lists them; needs pip install 'canspoofd[opendbc]')",
    )
    parser.set_defaults(profile_fallback=profile_default)
    parser.add_argument(
        "--method",
        choices=METHODS,
        default="kinematic",
        help="reconstruction: the kinematic model (Method I) or the regression (Method II)",
    )
    parser.add_argument(
        "--detector",
        choices=DETECTORS,
        default=DEFAULT_DETECTOR,
        help="detection rule: the estimator's consistency tests (default) or the paper's",
    )
    parser.add_argument(
        "--threshold-m",
        type=float,
        default=None,
        help="paper detector: distance threshold (default from the profile, 15 m)",
    )
    parser.add_argument(
        "--consecutive",
        type=int,
        default=None,
        help="paper detector: fixes over the threshold in a row "
        "(default 10 for Method I, 1 for II)",
    )
    parser.add_argument(
        "--positions",
        action="store_true",
        help="also emit position events "
        "(GPS, or the reconstruction while GPS is lost or distrusted)",
    )


def add_fleet_options(parser: argparse.ArgumentParser, *, metrics_file: bool = True) -> None:
    """The MQTT and metrics-file options live and replay share (sinks/mqtt.py, sinks/metrics.py);
    the bridge takes the MQTT ones alone (its --metrics-file is one it reads)."""
    group = parser.add_argument_group("fleet outputs")
    group.add_argument(
        "--mqtt",
        default=None,
        metavar="URL",
        help="also publish every event to an MQTT broker, mqtt://HOST[:PORT][/PREFIX] (mqtts:// "
        "for TLS): PREFIX/VEHICLE_ID/events, and the latest integrity state retained on "
        "PREFIX/VEHICLE_ID/state; QoS 1, a bounded queue while the broker is away (default "
        "prefix canspoofd). Needs pip install 'canspoofd[mqtt]'",
    )
    group.add_argument(
        "--mqtt-auth",
        default=None,
        metavar="FILE",
        help="TOML with the broker's username and password, and for mqtts:// ca_file, cert_file, "
        "key_file (paths relative to FILE)",
    )
    group.add_argument(
        "--vehicle-id",
        default=None,
        metavar="ID",
        help="this car's MQTT topic level and metrics label (default /etc/machine-id, else the "
        "hostname)",
    )
    group.add_argument(
        "--mqtt-queue",
        type=int,
        default=DEFAULT_QUEUE_SIZE,
        metavar="N",
        help=f"events held while the broker is away (default {DEFAULT_QUEUE_SIZE}); when full "
        "the oldest is dropped and counted",
    )
    group.add_argument(
        "--mqtt-flush-timeout",
        type=float,
        default=DEFAULT_FLUSH_TIMEOUT_S,
        metavar="S",
        help=f"at the end, how long to wait for the broker to take what is queued (default "
        f"{DEFAULT_FLUSH_TIMEOUT_S:g} s)",
    )
    if not metrics_file:
        return
    group.add_argument(
        "--metrics-file",
        default=None,
        metavar="PATH",
        help="write Prometheus metrics (counters, GPS trusted, the integrity state) to PATH, a "
        "*.prom file in node_exporter's textfile directory, replaced atomically",
    )


def vehicle_id_from_args(args: argparse.Namespace) -> str:
    return check_vehicle_id(args.vehicle_id if args.vehicle_id else default_vehicle_id())


def mqtt_config_from_args(args: argparse.Namespace) -> MqttConfig | None:
    """``--mqtt`` and its companions, checked; None without ``--mqtt``."""
    if not args.mqtt:
        if args.mqtt_auth:
            raise SourceError("--mqtt-auth needs --mqtt URL")
        return None
    if args.mqtt_queue <= 0:
        raise SourceError(f"--mqtt-queue must be positive, got {args.mqtt_queue}")
    if not (math.isfinite(args.mqtt_flush_timeout) and args.mqtt_flush_timeout >= 0.0):
        raise SourceError(
            f"--mqtt-flush-timeout must be 0 or more seconds, got {args.mqtt_flush_timeout}"
        )
    return MqttConfig(
        target=parse_mqtt_url(args.mqtt),
        vehicle_id=vehicle_id_from_args(args),
        auth=load_mqtt_auth(Path(args.mqtt_auth)) if args.mqtt_auth else MqttAuth(),
        queue_size=args.mqtt_queue,
    )


def can_plot(what: str) -> bool:
    """Whether matplotlib imports; if not, say on stderr that ``what`` is skipped and how to get it.

    Checked before a replay, so that a missing extra costs a warning, not the replay's time.
    """
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            f"canspoofd: warning: matplotlib is not installed, so no {what}: "
            "pip install 'canspoofd[plot]'",
            file=sys.stderr,
        )
        return False
    return True


def resolve_profile(args: argparse.Namespace) -> VehicleProfile:
    """``--vehicle``'s preset with ``--profile``'s keys over it, or the ``--profile`` file."""
    if getattr(args, "vehicle", None):
        from canspoofd.vehicles.presets import vehicle_profile

        return vehicle_profile(args.vehicle, args.profile)
    path = args.profile or getattr(args, "profile_fallback", None)
    if path is None:
        raise ProfileError(
            "pass --profile PATH (examples in dbc/) or --vehicle PLATFORM "
            "(canspoofd vehicles lists them)"
        )
    return load_profile(path)


def make_engine(
    args: argparse.Namespace,
    *,
    mode: Mode,
    profile: VehicleProfile | None = None,
    on_reject: RejectHook | None = None,
) -> Engine:
    profile = profile or resolve_profile(args)
    return Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        method=args.method,
        detector_name=args.detector,
        positions=args.positions,
        mode=mode,
        threshold_m=args.threshold_m,
        consecutive=args.consecutive,
        on_reject=on_reject,
    )


@contextmanager
def open_output(path: str | None) -> Iterator[TextIO | None]:
    """'-' is stdout, None is nowhere, anything else a file (parents created)."""
    if path is None:
        yield None
    elif path == "-":
        yield sys.stdout
    else:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        with target.open("w") as handle:
            yield handle
