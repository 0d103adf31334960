"""canspoofd calibrate: fit steering, speed, Method II and the noise figures on a trusted drive."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Literal

from canspoofd.commands.progress import Progress
from canspoofd.commands.replay import parse_gps_offset
from canspoofd.learn.calibration import PAPER_RATIO_RANGE, CalibrationResult, calibrate
from canspoofd.learn.noise_estimation import SEARCH_CAN_PERIOD_S, NoiseEstimate, estimate_noise
from canspoofd.learn.stamp_noise import StampNoise
from canspoofd.model.profile import (
    CALIBRATED_FIGURES,
    CalibratedFigure,
    VehicleProfile,
    load_profile,
    render_calibrated,
    render_profile,
)
from canspoofd.offline.gps_offset import estimate_gps_offset
from canspoofd.offline.replay import Drive, load_drive

# The bar counts the noise search's replays of the drive (``estimate_noise``'s progress).
BAR_FORMAT = "{desc}: {n:.0f} replays of the drive for the noise figures [{elapsed}, {rate_fmt}]"


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "calibrate",
        help="fit the profile's steering, speed and noise figures from a trusted drive",
        description="Fit the steering ratio (least squares on the drive's turns, checked "
        "with the paper's sweep over 11-20), the "
        "steering offset, the speed scale and the Method II regression from a "
        "drive where GPS is trusted, then the receiver and model noise figures "
        "the consistency tests rest on (the fix stamps' timing noise against the receiver's "
        "grid, the rest by maximum likelihood), and write them "
        "into a profile, with [vehicle] calibrated saying which figures were measured. A drive "
        "without turns (a motorway) gives the speed scale and the steering offset only; the "
        "profile's steering ratio is kept for the estimator and the online learner to finish.",
    )
    add_drive_arguments(parser, "calibrated")
    parser.add_argument(
        "--ratio-range",
        nargs=2,
        type=float,
        default=PAPER_RATIO_RANGE,
        metavar=("LO", "HI"),
        help="steering-ratio sweep range (default: the paper's 11 20)",
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--noise-only",
        action="store_true",
        help="keep the profile's steering and speed; estimate only the noise figures "
        "(a drive too straight to calibrate the steering still says how noisy GPS is)",
    )
    which.add_argument(
        "--no-noise",
        action="store_true",
        help="fit the steering and speed only and keep the profile's noise figures (the "
        "noise estimate takes most of the time: it replays up to ten minutes of the drive "
        "for every trial)",
    )
    parser.set_defaults(func=run)


def add_drive_arguments(parser: argparse.ArgumentParser, written: str) -> None:
    """The trusted drive, the profile to start from and where the ``written`` one goes: what
    ``calibrate`` and ``commission`` both take."""
    parser.add_argument("--can", required=True, help="CAN log of the drive")
    parser.add_argument("--gps", required=True, help="NMEA file of the same drive")
    parser.add_argument("--profile", required=True, help="the profile to start from")
    parser.add_argument(
        "--out",
        help=f"where to write the {written} profile (default: PROFILE.{written}.toml)",
    )
    parser.add_argument(
        "--gps-offset",
        type=parse_gps_offset,
        default=None,
        metavar="auto|SECONDS",
        help="the GPS log's clock less the CAN log's, as for replay: the fixes are moved by minus "
        "this onto the CAN clock before anything is learned ('auto': estimated from the drive)",
    )
    parser.set_defaults(written=written)


def trusted_drive(args: argparse.Namespace) -> tuple[VehicleProfile, Drive, Path]:
    """The profile, the drive (its fixes on the CAN clock if asked) and where to write, from
    ``add_drive_arguments``'s options."""
    profile = load_profile(args.profile)
    drive = load_drive(profile, args.can, args.gps)
    if args.gps_offset is not None:
        drive = drive.with_gps_offset(resolve_gps_offset(args.gps_offset, profile, drive))
    out = Path(args.out) if args.out else Path(args.profile).with_suffix(f".{args.written}.toml")
    return profile, drive, out


def write_profile(profile: VehicleProfile, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_profile(profile, relative_to=out.parent.resolve()))
    print(f"wrote {out}")


def run(args: argparse.Namespace) -> int:
    profile, drive, out = trusted_drive(args)
    noise: NoiseEstimate | None
    result: CalibrationResult | None = None
    # The noise figures' replays of the drive, as many as the search takes: a bar without total.
    with Progress("calibrate", total=None, unit="replay", bar_format=BAR_FORMAT) as bar:
        if args.noise_only:
            noise = estimate_noise(profile, drive, progress=bar.to)
            calibrated = noise.apply(profile)
        else:
            result = calibrate(
                profile,
                drive,
                ratio_range=tuple(args.ratio_range),
                noise=not args.no_noise,
                progress=bar.to,
            )
            calibrated, noise = result.apply(profile), result.noise
    if result is not None:
        _print_car(result, profile)
        print(_what_was_calibrated(result, profile))
    if noise is not None:
        print_noise(noise, profile)
    write_profile(calibrated, out)
    return 0


def resolve_gps_offset(
    choice: float | Literal["auto"], profile: VehicleProfile, drive: Drive
) -> float:
    if choice != "auto":
        return choice
    estimate = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
    )
    print(
        f"gps offset             {estimate.offset_s:+.3f} s +- {estimate.sigma_s:.3f} "
        f"({len(estimate.used)} segments): fixes moved by {-estimate.offset_s:+.3f} s onto "
        "the CAN clock"
    )
    return estimate.offset_s


FIGURE_NAMES: dict[CalibratedFigure, str] = {
    "steering_ratio": "steering ratio",
    "steering_offset_deg": "steering offset",
    "speed_scale": "speed scale",
}


def _what_was_calibrated(result: CalibrationResult, profile: VehicleProfile) -> str:
    """One line: the figures measured, those not and why, and who finishes them."""
    measured = [FIGURE_NAMES[f] for f in CALIBRATED_FIGURES if f in result.measured]
    missing = [FIGURE_NAMES[f] for f in CALIBRATED_FIGURES if f not in result.measured]
    written = render_calibrated(result.calibrated(profile))
    if not missing:
        return f"calibrated             {', '.join(measured)} (calibrated = {written})"
    why = f" ({result.partial_reason})" if result.partial_reason else ""
    it, them = ("it stays", "it") if len(missing) == 1 else ("they stay", "them")
    return (
        f"calibrated             {', '.join(measured) or 'nothing'}; not {', '.join(missing)}"
        f"{why}: {it} the profile's, and the estimator and the online learner finish {them} at "
        f"the first junctions (calibrated = {written})"
    )


def _print_car(result: CalibrationResult, profile: VehicleProfile) -> None:
    b, k, r = result.before_kinematic, result.after_kinematic, result.after_regression
    print(
        f"spans used             {result.spans} ({result.turning_s:.0f} s turning, "
        f"{result.straight_s:.0f} s straight)"
    )
    if result.steering_ratio_least_squares is None:
        print(f"steering ratio         {result.steering_ratio:.2f} (the profile's: not measured)")
        print(
            f"steering offset        {result.steering_offset_deg:+.2f} deg (least squares at the "
            f"profile's ratio {result.steering_offset_least_squares_deg:+.2f} "
            f"+- {result.steering_offset_sigma_deg:.2f})"
        )
    else:
        _print_ratio(result, profile)
        print(
            f"steering offset        {result.steering_offset_deg:+.2f} deg (sweep; least "
            f"squares {result.steering_offset_least_squares_deg:+.2f})"
        )
    print(f"speed scale            {result.speed_scale:.4f} +- {result.speed_scale_sigma:.4f}")
    if r is not None:
        print(
            "Method II curvature    coeffs "
            f"{', '.join(f'{c:.4g}' for c in result.regression_coeffs)}"
            f" (heading rms {result.heading_rms_deg:.2f} deg per span)"
        )
    print(
        f"reconstruction error   before: mean {b.mean_m:.2f} m, max {b.max_m:.2f} m (CAN held at "
        f"{1.0 / SEARCH_CAN_PERIOD_S:g} Hz, as the sweep replays it)"
    )
    print(f"                       after, Method I: mean {k.mean_m:.2f} m, max {k.max_m:.2f} m")
    if r is not None:
        print(
            f"                       after, Method II: mean {r.mean_m:.2f} m, max {r.max_m:.2f} m"
        )


def _print_ratio(result: CalibrationResult, profile: VehicleProfile) -> None:
    """Which ratio was written, and the two measurements it was chosen from."""
    swept, turns = result.steering_ratio_swept, result.steering_ratio_least_squares
    sigma = f"+- {100.0 * result.steering_ratio_sigma:.0f} %"
    source = {
        "sweep": f"{sigma} (the sweep; least squares on the turns {turns:.2f})",
        "least_squares": f"{sigma} (least squares on the turns; the sweep's {swept:.2f} "
        "disagrees: its error is mostly the straights')",
        "profile": f"(the profile's, kept: sweep {swept:.2f}, least squares on the turns "
        f"{turns:.2f})",
    }[result.steering_ratio_source]
    print(
        f"steering ratio         {result.steering_ratio:.2f} {source}; profile had "
        f"{profile.steering_ratio:.2f}"
    )


def _print_stamps(stamps: StampNoise, profile: VehicleProfile) -> None:
    print(
        f"fix stamps             {stamps.measured_s:.3f} s rms off the receiver's "
        f"{1.0 / stamps.period_s:g} Hz grid over {stamps.fixes} fixes (profile had "
        f"{profile.estimator.gps_time_sigma_s:g})"
    )
    if stamps.capped:
        print(
            f"  kept at {stamps.sigma_s:g} s: more would hide a 30 m jump at motorway speed. "
            "Expect false alarms from this logger; one that stamps each fix with the receiver's "
            "UTC has none of this noise"
        )


def print_noise(noise: NoiseEstimate, profile: VehicleProfile) -> None:
    if noise.stamps is not None:
        _print_stamps(noise.stamps, profile)
    best, was = noise.at_estimate, noise.at_profile
    held = f", CAN held {noise.can_period_s * 1e3:.0f} ms" if noise.can_period_s > 0.0 else ""
    print(
        f"noise figures          maximum likelihood over {best.fixes} fixes, "
        f"{best.innovations} innovations ({noise.evaluations} replays of "
        f"{noise.searched_s:.0f} s from {noise.searched_from_s:.0f} s in, the stretch that "
        f"turns most{held})"
    )
    for name, value in noise.figures.items():
        if name in noise.identified:
            note = f"+- {100.0 * noise.sigma_log[name]:.0f} % estimated"
        else:
            note = "not identified by this drive: kept"
        print(f"  {name:<22} {value:<8g} {note} (profile had {getattr(profile.estimator, name):g})")
    print(
        f"  mean NIS               {best.mean_nis:.2f} (2 if consistent; "
        f"the profile's figures gave {was.mean_nis:.2f})"
    )
    print(
        f"  log-likelihood         {best.log_likelihood:.1f} "
        f"(the profile's figures: {was.log_likelihood:.1f})"
    )
