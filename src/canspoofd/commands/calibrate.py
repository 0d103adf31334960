"""canspoofd calibrate: fit steering, speed, Method II and the noise figures on a trusted drive."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from canspoofd.learn.calibration import PAPER_RATIO_RANGE, CalibrationResult, calibrate
from canspoofd.learn.noise_estimation import NoiseEstimate, estimate_noise
from canspoofd.model.profile import VehicleProfile, load_profile, render_profile
from canspoofd.offline.replay import load_drive


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "calibrate",
        help="fit the profile's steering, speed and noise figures from a trusted drive",
        description="Fit the steering ratio (the paper's sweep over 11-20, refined), the "
        "steering offset, the speed scale and the Method II regression from a "
        "drive where GPS is trusted, then the receiver and model noise figures "
        "the consistency tests rest on (maximum likelihood), and write them "
        "into a profile.",
    )
    parser.add_argument("--can", required=True, help="CAN log of the drive")
    parser.add_argument("--gps", required=True, help="NMEA file of the same drive")
    parser.add_argument("--profile", required=True, help="the profile to start from")
    parser.add_argument(
        "--out", help="where to write the calibrated profile (default: PROFILE.calibrated.toml)"
    )
    parser.add_argument(
        "--ratio-range",
        nargs=2,
        type=float,
        default=PAPER_RATIO_RANGE,
        metavar=("LO", "HI"),
        help="steering-ratio sweep range (default: the paper's 11 20)",
    )
    parser.add_argument(
        "--noise-only",
        action="store_true",
        help="keep the profile's steering and speed; estimate only the noise figures "
        "(a drive too straight to calibrate the steering still says how noisy GPS is)",
    )
    parser.set_defaults(func=run)


def _progress(evaluations: int) -> None:
    if evaluations % 10 == 0:
        print(
            f"canspoofd calibrate: noise figures, {evaluations} replays of the drive so far",
            file=sys.stderr,
        )


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    drive = load_drive(profile, args.can, args.gps)
    out = Path(args.out) if args.out else Path(args.profile).with_suffix(".calibrated.toml")
    noise: NoiseEstimate | None
    if args.noise_only:
        noise = estimate_noise(profile, drive, progress=_progress)
        calibrated = noise.apply(profile)
    else:
        result = calibrate(profile, drive, ratio_range=tuple(args.ratio_range), progress=_progress)
        calibrated, noise = result.apply(profile), result.noise
        _print_car(result, profile)
    if noise is not None:
        _print_noise(noise, profile)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_profile(calibrated, relative_to=out.parent.resolve()))
    print(f"wrote {out}")
    return 0


def _print_car(result: CalibrationResult, profile: VehicleProfile) -> None:
    b, k, r = result.before_kinematic, result.after_kinematic, result.after_regression
    print(f"spans used             {result.spans} ({result.turning_s:.0f} s turning)")
    print(
        f"steering ratio         {result.steering_ratio:.2f} (sweep; least squares "
        f"{result.steering_ratio_least_squares:.2f}; profile had {profile.steering_ratio:.2f})"
    )
    print(
        f"steering offset        {result.steering_offset_deg:+.2f} deg (least squares "
        f"{result.steering_offset_least_squares_deg:+.2f})"
    )
    print(f"speed scale            {result.speed_scale:.4f}")
    print(
        f"Method II curvature    coeffs {', '.join(f'{c:.4g}' for c in result.regression_coeffs)}"
        f" (heading rms {result.heading_rms_deg:.2f} deg per span)"
    )
    print(f"reconstruction error   before: mean {b.mean_m:.2f} m, max {b.max_m:.2f} m")
    print(f"                       after, Method I: mean {k.mean_m:.2f} m, max {k.max_m:.2f} m")
    print(f"                       after, Method II: mean {r.mean_m:.2f} m, max {r.max_m:.2f} m")


def _print_noise(noise: NoiseEstimate, profile: VehicleProfile) -> None:
    best, was = noise.at_estimate, noise.at_profile
    print(
        f"noise figures          maximum likelihood over {best.fixes} fixes, "
        f"{best.innovations} innovations ({noise.evaluations} replays)"
    )
    for name, value in noise.figures.items():
        note = "estimated" if name in noise.identified else "not identified by this drive: kept"
        print(f"  {name:<22} {value:<8g} {note} (profile had {getattr(profile.estimator, name):g})")
    print(
        f"  mean NIS               {best.mean_nis:.2f} (2 if consistent; "
        f"the profile's figures gave {was.mean_nis:.2f})"
    )
    print(
        f"  log-likelihood         {best.log_likelihood:.1f} "
        f"(the profile's figures: {was.log_likelihood:.1f})"
    )
