"""canspoofd calibrate: fit steering ratio, offset, speed scale and Method II from a trusted drive."""

from __future__ import annotations

import argparse
from pathlib import Path

from canspoofd.calibration import PAPER_RATIO_RANGE, calibrate
from canspoofd.profile import load_profile, render_profile
from canspoofd.replay import load_drive


def add_subparser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("calibrate", help="fit the profile's steering and speed from a trusted drive",
                            description="Fit the steering ratio (the paper's sweep over 11-20, refined), the "
                                        "steering offset, the speed scale and the Method II regression from a "
                                        "drive where GPS is trusted, and write them into a profile.")
    parser.add_argument("--can", required=True, help="CAN log of the drive")
    parser.add_argument("--gps", required=True, help="NMEA file of the same drive")
    parser.add_argument("--profile", required=True, help="the profile to start from")
    parser.add_argument("--out", help="where to write the calibrated profile (default: PROFILE.calibrated.toml)")
    parser.add_argument("--ratio-range", nargs=2, type=float, default=PAPER_RATIO_RANGE, metavar=("LO", "HI"),
                        help="steering-ratio sweep range (default: the paper's 11 20)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    drive = load_drive(profile, args.can, args.gps)
    result = calibrate(profile, drive, ratio_range=tuple(args.ratio_range))
    out = Path(args.out) if args.out else Path(args.profile).with_suffix(".calibrated.toml")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_profile(result.apply(profile), relative_to=out.parent.resolve()))
    b, k, r = result.before_kinematic, result.after_kinematic, result.after_regression
    print(f"spans used             {result.spans} ({result.turning_s:.0f} s turning)")
    print(f"steering ratio         {result.steering_ratio:.2f} (sweep; least squares {result.steering_ratio_least_squares:.2f};"
          f" profile had {profile.steering_ratio:.2f})")
    print(f"steering offset        {result.steering_offset_deg:+.2f} deg (least squares "
          f"{result.steering_offset_least_squares_deg:+.2f})")
    print(f"speed scale            {result.speed_scale:.4f}")
    print(f"Method II curvature    coeffs {', '.join(f'{c:.4g}' for c in result.regression_coeffs)}"
          f" (heading rms {result.heading_rms_deg:.2f} deg per span)")
    print(f"reconstruction error   before: mean {b.mean_m:.2f} m, max {b.max_m:.2f} m")
    print(f"                       after, Method I: mean {k.mean_m:.2f} m, max {k.max_m:.2f} m")
    print(f"                       after, Method II: mean {r.mean_m:.2f} m, max {r.max_m:.2f} m")
    print(f"wrote {out}")
    return 0
