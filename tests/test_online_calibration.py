"""The online learner recovers a known ratio, offset and speed scale while GPS is trusted, and
nothing else."""

from __future__ import annotations

import heapq
import math
from dataclasses import replace

import pytest

from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import GpsFix, SpeedSample, SteeringSample
from canspoofd.offline.replay import load_drive
from canspoofd.sim.simulate import SimConfig, simulate, write_drive
from conftest import PROFILES

TRUE_RATIO, TRUE_OFFSET_DEG, TRUE_SCALE = 15.0, 2.0, 1.0 / 1.02  # CAN reads 2 % fast


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    profile = load_profile(PROFILES / "demo.toml")
    cfg = SimConfig(
        duration_s=240.0,
        seed=12,
        true_steering_ratio=TRUE_RATIO,
        true_steering_offset_deg=TRUE_OFFSET_DEG,
        speed_scale_error=0.02,
    )
    prefix = tmp_path_factory.mktemp("online") / "drive"
    write_drive(
        simulate(cfg, profile), prefix, command=["test"], profile_path=str(PROFILES / "demo.toml")
    )
    return profile, load_drive(profile, f"{prefix}.log", f"{prefix}.nmea")


def run(calibrator, drive, trusted=lambda fix: True, on_fix=None):
    merged = heapq.merge(
        ((s.time, 0, s) for s in drive.samples),
        ((f.time, 1, f) for f in drive.fixes),
        key=lambda item: (item[0], item[1]),
    )
    for _, kind, item in merged:
        if kind == 0:
            calibrator.feed_sample(item)
        else:
            calibrator.feed_fix(item, trusted(item))
            if on_fix is not None:
                on_fix(item)
    return calibrator.current()


def test_converges_near_the_truth(simulated):
    profile, drive = simulated
    assert profile.steering_ratio == 12.4 and profile.speed_scale == 1.0
    learned = run(OnlineCalibrator(profile), drive)
    assert learned.steering_ratio == pytest.approx(TRUE_RATIO, abs=0.5)
    assert learned.steering_offset_deg == pytest.approx(TRUE_OFFSET_DEG, abs=0.5)
    assert learned.speed_scale == pytest.approx(TRUE_SCALE, rel=0.005)
    assert learned.spans_used > 500 and learned.updated_time is not None


def test_reports_the_prior_until_enough_turning(simulated):
    profile, drive = simulated
    early = replace(
        drive,
        fixes=drive.fixes[:50],
        samples=[s for s in drive.samples if s.time < drive.fixes[50].time],
    )
    learned = run(OnlineCalibrator(profile), early)
    assert (learned.steering_ratio, learned.steering_offset_deg, learned.speed_scale) == (
        12.4,
        0.0,
        1.0,
    )


def test_nothing_after_untrusted_or_frozen_changes_it(simulated):
    profile, drive = simulated
    cut = drive.fixes[0].time + 120.0
    reference = run(
        OnlineCalibrator(profile),
        replace(
            drive,
            fixes=[f for f in drive.fixes if f.time <= cut],
            samples=[s for s in drive.samples if s.time <= cut],
        ),
    )
    # The rest of the drive spoofed and poisoned (a different car), but marked untrusted: no change.
    poisoned = replace(
        drive,
        samples=[
            replace(s, steering_wheel_rad=3 * s.steering_wheel_rad)
            if isinstance(s, SteeringSample) and s.time > cut
            else s
            for s in drive.samples
        ],
    )
    assert run(OnlineCalibrator(profile), poisoned, trusted=lambda f: f.time <= cut) == reference

    calibrator = OnlineCalibrator(profile)
    run(
        calibrator,
        poisoned,
        on_fix=lambda f: calibrator.freeze("suspect") if f.time >= cut else None,
    )
    assert (
        calibrator.current() == reference
        and calibrator.frozen
        and calibrator.freeze_reason == "suspect"
    )
    assert calibrator.counts["fixes_while_frozen"] > 0


def test_bounds_hold_on_garbage(demo_profile):
    calibrator = OnlineCalibrator(demo_profile)
    t, lat, lon = 1767225600.0, 42.3, -83.23
    for i in range(6000):  # 10 minutes at 10 Hz: CAN claims a 20 m/s swerve, GPS drifts and spins
        now = t + 0.1 * i
        calibrator.feed_sample(SpeedSample(now, 20.0))
        calibrator.feed_sample(SteeringSample(now + 0.01, 1.5 * math.sin(i / 7.0)))
        if i % 2 == 0:
            calibrator.feed_fix(
                GpsFix(now + 0.02, lat + 1e-4 * math.sin(i / 3.0), lon + 2e-5 * i), True
            )
        learned = calibrator.current()
        assert 6.2 <= learned.steering_ratio <= 24.8
        assert -15.0 <= learned.steering_offset_deg <= 15.0 and 0.9 <= learned.speed_scale <= 1.1


def test_deterministic(simulated):
    profile, drive = simulated
    assert run(OnlineCalibrator(profile), drive) == run(OnlineCalibrator(profile), drive)
