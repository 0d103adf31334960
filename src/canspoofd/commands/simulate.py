"""canspoofd simulate: a synthetic drive as a candump log, an NMEA file and its ground truth."""

from __future__ import annotations

import argparse

from canspoofd import data
from canspoofd.commands.progress import Progress, staged
from canspoofd.errors import CanspoofdError
from canspoofd.model.profile import load_profile
from canspoofd.sim.simulate import (
    ATTACKS,
    DEFAULT_ORIGIN,
    DEFAULT_START_TIME,
    SCENARIOS,
    AttackSpec,
    LoggerGap,
    SimConfig,
    reproduce_command,
    simulate,
    write_drive,
)

# The bar in seconds of the drive, per stage (the driving advances each simulated second).
BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s simulated [{elapsed}]"


def _origin(text: str) -> tuple[float, float]:
    try:
        lat, lon = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, got {text!r}") from None
    if not (-80.0 <= lat <= 80.0 and -180.0 <= lon <= 180.0):
        raise argparse.ArgumentTypeError(f"origin {lat},{lon} is out of range")
    return lat, lon


def _logger_gap(text: str) -> LoggerGap:
    try:
        start_s, duration_s = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected START,SECONDS (e.g. 60,7), got {text!r}"
        ) from None
    return LoggerGap(start_s, duration_s)


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "simulate",
        help="generate a synthetic drive (candump log + NMEA + truth JSON)",
        description="Drive the profile's car (the kinematic model) on a synthetic road and write "
        "PREFIX.log (candump -L), PREFIX.nmea (RMC+GGA) and PREFIX.json (ground truth). "
        "The same arguments always give byte-identical files.",
    )
    parser.add_argument(
        "--out", required=True, metavar="PREFIX", help="output prefix: PREFIX.log/.nmea/.json"
    )
    parser.add_argument(
        "--profile",
        default=None,
        help=f"vehicle profile TOML (default: the bundled {data.DEMO_PROFILE}, the demo car)",
    )
    parser.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default="urban",
        help="urban: a street grid, blocks 100-200 m, turns and stop signs, 12-15 m/s; "
        "highway: long gentle curves at 25-30 m/s",
    )
    parser.add_argument("--duration", type=float, default=180.0, help="seconds (default 180)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument(
        "--gps-rate", type=float, default=5.0, help="GPS epochs per second, 1-20 (default 5)"
    )
    parser.add_argument(
        "--gps-update-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="new positions per second, 1 to --gps-rate; between them the receiver prints the "
        "last one again (default: a new one every epoch)",
    )
    parser.add_argument(
        "--gps-position-only",
        action="store_true",
        help="the receiver reports no speed or course (RMC fields empty)",
    )
    parser.add_argument(
        "--logger-gap",
        type=_logger_gap,
        action="append",
        default=[],
        metavar="START,SECONDS",
        help="the logger records nothing (CAN or NMEA) for SECONDS from START s into the drive, "
        "while the car drives on; repeatable",
    )
    parser.add_argument(
        "--start-time",
        type=float,
        default=DEFAULT_START_TIME,
        help="UNIX time of the drive start, shared by CAN and GPS (default 2026-01-01T00:00:00Z)",
    )
    parser.add_argument(
        "--origin",
        type=_origin,
        default=DEFAULT_ORIGIN,
        metavar="LAT,LON",
        help="where the drive starts (default %(default)s, Dearborn MI)",
    )
    parser.add_argument(
        "--interface", default="vcan0", help="interface name written in the log (default vcan0)"
    )
    car = parser.add_argument_group("the true car (for calibration tests)")
    car.add_argument(
        "--true-steering-ratio",
        type=float,
        default=None,
        help="the car's real steering ratio (default: the profile's)",
    )
    car.add_argument(
        "--true-steering-offset-deg",
        type=float,
        default=0.0,
        help="steering-wheel reading with the wheels straight (default 0)",
    )
    car.add_argument(
        "--speed-scale-error",
        type=float,
        default=0.0,
        help="CAN speed = true speed * (1 + this), e.g. 0.02 for a 2%% over-reading (default 0)",
    )
    car.add_argument(
        "--gps-noise-scale",
        type=float,
        default=1.0,
        help="multiplies the receiver noise; 0 gives exact fixes (default 1)",
    )
    car.add_argument(
        "--sensor-noise-scale",
        type=float,
        default=1.0,
        help="multiplies the CAN sensor noise; quantisation stays (default 1)",
    )
    attack = parser.add_argument_group("attack")
    attack.add_argument(
        "--attack",
        choices=ATTACKS,
        default="none",
        help="turn: at the first turn after --attack-start the GPS turns the other way; "
        "jump: a --jump-m offset to the left; drift: a left offset growing at --drift-mps; "
        "freeze: the last fix repeated with speed 0; delay: the truth --delay-s ago; "
        "push: the truth --delay-s ahead; dropout: --dropout-s of no-fix sentences",
    )
    attack.add_argument(
        "--attack-start", type=float, default=60.0, help="seconds from the drive start (default 60)"
    )
    attack.add_argument(
        "--attack-duration",
        type=float,
        default=None,
        help="seconds (default: to the end of the drive; dropout: --dropout-s)",
    )
    attack.add_argument(
        "--jump-m", type=float, default=50.0, help="jump: offset in metres (default 50)"
    )
    attack.add_argument(
        "--drift-mps", type=float, default=1.0, help="drift: rate in m/s (default 1.0)"
    )
    attack.add_argument(
        "--delay-s",
        type=float,
        default=3.0,
        help="delay / push: seconds behind / ahead of the truth (default 3)",
    )
    attack.add_argument(
        "--dropout-s", type=float, default=30.0, help="dropout: seconds without fix (default 30)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile_path = str(data.profile_path() if args.profile is None else args.profile)
    profile = load_profile(profile_path)
    cfg = SimConfig(
        scenario=args.scenario,
        duration_s=args.duration,
        seed=args.seed,
        gps_rate_hz=args.gps_rate,
        gps_update_hz=args.gps_update_rate,
        gps_position_only=args.gps_position_only,
        logger_gaps=tuple(args.logger_gap),
        start_time=args.start_time,
        origin_lat_deg=args.origin[0],
        origin_lon_deg=args.origin[1],
        true_steering_ratio=args.true_steering_ratio or profile.steering_ratio,
        true_steering_offset_deg=args.true_steering_offset_deg,
        speed_scale_error=args.speed_scale_error,
        gps_noise_scale=args.gps_noise_scale,
        sensor_noise_scale=args.sensor_noise_scale,
        interface=args.interface,
        attack=AttackSpec(
            kind=args.attack,
            start_s=args.attack_start,
            duration_s=args.attack_duration,
            jump_m=args.jump_m,
            drift_mps=args.drift_mps,
            delay_s=args.delay_s,
            dropout_s=args.dropout_s,
        ),
    )
    with Progress("simulate", total=cfg.duration_s, unit="s", bar_format=BAR_FORMAT) as bar:
        say = staged(bar, cfg.duration_s)
        try:
            drive = simulate(cfg, profile, progress=say)
        except ValueError as exc:
            raise CanspoofdError(str(exc)) from None
        command = reproduce_command(cfg, profile_path=profile_path, out=args.out)
        say("writing the files", 0.0)
        log, nmea, meta = write_drive(drive, args.out, command=command, profile_path=profile_path)
    attack = "no attack"
    if drive.attack is not None:
        attack = (
            f"attack {drive.attack.kind} from t+{drive.attack.start_s:.1f} s "
            f"to t+{drive.attack.end_s:.1f} s"
        )
    print(
        f"wrote {log} ({len(drive.frames)} frames, {log.stat().st_size / 1e6:.1f} MB), "
        f"{nmea} ({len(drive.gps.time_s)} epochs), {meta}: {cfg.scenario} {cfg.duration_s:g} s, "
        f"{drive.truth.progress_m[-1] / 1000.0:.2f} km, {attack}"
    )
    return 0
