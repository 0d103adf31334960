"""canspoofd commission: what the daemon learns of a car, learned on one trusted drive, and the
noise figures under the priors the profile then claims."""

from __future__ import annotations

import argparse

from canspoofd.commands.calibrate import (
    BAR_FORMAT,
    add_drive_arguments,
    print_noise,
    trusted_drive,
    write_profile,
)
from canspoofd.commands.progress import Progress
from canspoofd.learn.commission import commission_estimate
from canspoofd.model.profile import render_calibrated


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
    add_drive_arguments(parser, "commissioned")
    parser.add_argument(
        "--no-noise",
        action="store_true",
        help="learn the car's figures only and keep the profile's noise figures (the noise "
        "estimate takes most of the time)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile, drive, out = trusted_drive(args)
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
    write_profile(commissioned, out)
    return 0
