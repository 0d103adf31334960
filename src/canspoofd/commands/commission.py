"""canspoofd commission: what the daemon learns of a car, learned on one trusted drive, and the
noise figures under the priors the profile then claims."""

from __future__ import annotations

import argparse
from pathlib import Path

from canspoofd.commands.calibrate import BAR_FORMAT, print_noise, resolve_gps_offset
from canspoofd.commands.progress import Progress
from canspoofd.commands.replay import parse_gps_offset
from canspoofd.learn.commission import commission_estimate
from canspoofd.model.profile import load_profile, render_calibrated, render_profile
from canspoofd.offline.replay import load_drive


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "commission",
        help="learn a profile from one trusted drive as the daemon would, and its noise figures",
        description="Replay a drive whose GPS is known good through the estimator with the "
        "online learner (--state-dir's), every fix trusted, and write the profile the daemon "
        "would start from next: the steering ratio and offset, the speed scale and the "
        "receiver's latency as learned, [vehicle] calibrated listing those learned well. Then "
        "the fix stamps' timing noise and the receiver's and the model's noise figures, by "
        "maximum likelihood under the priors that profile claims. What the cross-drive "
        "evaluation tests out of sample (docs/design.md).",
    )
    parser.add_argument("--can", required=True, help="CAN log of the drive")
    parser.add_argument("--gps", required=True, help="NMEA file of the same drive")
    parser.add_argument("--profile", required=True, help="the profile to start from")
    parser.add_argument(
        "--out", help="where to write the profile (default: PROFILE.commissioned.toml)"
    )
    parser.add_argument(
        "--gps-offset",
        type=parse_gps_offset,
        default=None,
        metavar="auto|SECONDS",
        help="the GPS log's clock less the CAN log's, as for replay: the fixes are moved by minus "
        "this onto the CAN clock first ('auto': estimated from the drive)",
    )
    parser.add_argument(
        "--no-noise",
        action="store_true",
        help="learn the car's figures only and keep the profile's noise figures (the noise "
        "estimate takes most of the time)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    drive = load_drive(profile, args.can, args.gps)
    if args.gps_offset is not None:
        drive = drive.with_gps_offset(resolve_gps_offset(args.gps_offset, profile, drive))
    out = Path(args.out) if args.out else Path(args.profile).with_suffix(".commissioned.toml")
    with Progress("commission", total=None, unit="replay", bar_format=BAR_FORMAT) as bar:
        commissioned, noise = commission_estimate(
            profile, drive, noise=not args.no_noise, progress=bar.to
        )
    for name, unit, before, after in (
        ("steering ratio", "", profile.steering_ratio, commissioned.steering_ratio),
        ("steering offset", " deg", profile.steering_offset_deg, commissioned.steering_offset_deg),
        ("speed scale", "", profile.speed_scale, commissioned.speed_scale),
        (
            "receiver latency",
            " s",
            profile.estimator.gps_latency_s,
            commissioned.estimator.gps_latency_s,
        ),
    ):
        print(f"{name:<22} {after:.4g}{unit} (profile had {before:.4g}{unit})")
    print(f"calibrated             {render_calibrated(commissioned.calibrated)}")
    if noise is not None:
        print_noise(noise, profile)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_profile(commissioned, relative_to=out.parent.resolve()))
    print(f"wrote {out}")
    return 0
