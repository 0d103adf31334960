"""The integrator against closed-form tracks: a straight line and a circle of radius
l / tan(phi)."""

import math

import pytest

from canspoofd.core.kinematics import KinematicModel, Pose
from canspoofd.core.paper.integrator import StepOutcome, StreamingIntegrator
from canspoofd.core.paper.regression import RegressionModel, default_coeffs
from canspoofd.model.samples import SpeedSample, SteeringSample

WHEELBASE_M, RATIO = 2.7, 12.4


def _drive(integrator, speed_mps, wheel_rad, seconds, rate_hz=100.0, t0=0.0):
    n = int(seconds * rate_hz)
    for k in range(n + 1):
        t = t0 + k / rate_hz
        integrator.feed(SpeedSample(t, speed_mps))
        integrator.feed(SteeringSample(t, wheel_rad))
    return integrator


@pytest.mark.parametrize(
    "model",
    [KinematicModel(WHEELBASE_M, RATIO), RegressionModel(default_coeffs(WHEELBASE_M, RATIO))],
)
def test_straight_line(model):
    integ = StreamingIntegrator(model, pose=Pose(0.0, 0.0, math.radians(30)))
    _drive(integ, 12.0, 0.0, 10.0)
    assert integ.pose.x_m == pytest.approx(120.0 * math.cos(math.radians(30)), abs=1e-9)
    assert integ.pose.y_m == pytest.approx(120.0 * math.sin(math.radians(30)), abs=1e-9)
    assert integ.pose.heading_rad == pytest.approx(math.radians(30))
    assert integ.odometer_m == pytest.approx(120.0)


def test_kinematic_circle_has_radius_l_over_tan_phi():
    model = KinematicModel(WHEELBASE_M, RATIO)
    wheel = math.radians(180.0)  # phi = 14.5 deg
    phi = wheel / RATIO
    radius = WHEELBASE_M / math.tan(phi)
    speed = 8.0
    # One full lap: the rear axle moves at v cos(phi) and turns at v sin(phi) / l.
    lap_s = 2 * math.pi / (speed * math.sin(phi) / WHEELBASE_M)
    integ = StreamingIntegrator(model)
    points = []
    rate = 1000.0
    for k in range(int(lap_s * rate) + 1):
        t = k / rate
        integ.feed(SpeedSample(t, speed))
        integ.feed(SteeringSample(t, wheel))
        points.append((integ.pose.x_m, integ.pose.y_m))
    # Starting at the origin heading east and turning left, the centre is at (0, R).
    radii = [math.hypot(x, y - radius) for x, y in points[len(points) // 8 :]]
    assert (
        max(abs(r - radius) for r in radii) < 0.01 * radius
    )  # explicit Euler drifts outward slowly
    assert math.hypot(*points[-1]) < 0.05 * radius  # back where it started
    assert integ.pose.heading_rad == pytest.approx(2 * math.pi, abs=0.01)


def test_regression_circle_has_radius_one_over_curvature():
    coeffs = (0.0, 0.03, 0.0, 0.0)
    model = RegressionModel(coeffs)
    wheel = 0.5
    radius = 1 / (0.03 * wheel)
    integ = StreamingIntegrator(model)
    _drive(integ, 10.0, wheel, math.pi * radius / 10.0, rate_hz=1000.0)  # half a lap
    assert integ.pose.x_m == pytest.approx(0.0, abs=0.02 * radius)
    assert integ.pose.y_m == pytest.approx(2 * radius, rel=0.01)
    assert integ.pose.heading_rad == pytest.approx(math.pi, rel=1e-3)


def test_offset_and_speed_scale_are_applied():
    model = KinematicModel(WHEELBASE_M, RATIO, steering_offset_rad=math.radians(5))
    integ = StreamingIntegrator(model, speed_scale=1.1)
    _drive(integ, 10.0, math.radians(5), 5.0)  # the offset is "straight ahead"
    assert integ.pose.y_m == pytest.approx(0.0, abs=1e-9)
    assert integ.pose.x_m == pytest.approx(55.0)


def test_time_backwards_is_dropped_and_gaps_flagged():
    integ = StreamingIntegrator(KinematicModel(WHEELBASE_M, RATIO), max_gap_s=0.5)
    assert integ.feed(SpeedSample(10.0, 5.0)) is StepOutcome.WAITING
    assert integ.feed(SteeringSample(10.0, 0.0)) is StepOutcome.WAITING
    assert integ.feed(SpeedSample(11.0, 5.0)) is StepOutcome.GAP
    before = integ.pose
    assert integ.feed(SpeedSample(10.5, 50.0)) is StepOutcome.BACKWARDS
    assert integ.pose == before and integ.speed_mps == 5.0 and integ.time == 11.0
    assert integ.feed(SteeringSample(11.1, 0.0)) is StepOutcome.OK
    assert integ.pose.x_m == pytest.approx(5.5)


def test_pose_at_extrapolates_without_mutating():
    integ = _drive(StreamingIntegrator(KinematicModel(WHEELBASE_M, RATIO)), 10.0, 0.0, 1.0)
    ahead = integ.pose_at(integ.time + 0.2)
    assert ahead.x_m == pytest.approx(integ.pose.x_m + 2.0)
    assert integ.pose.x_m == pytest.approx(10.0)


def test_a_clock_only_integrator_keeps_time_and_held_values_but_has_no_pose():
    """The estimator's pipeline keeps its own runs: the engine's integrator is its CAN clock."""
    model = KinematicModel(WHEELBASE_M, RATIO)
    clock = _drive(StreamingIntegrator(model, track_pose=False), 12.0, 0.3, 2.0)
    full = _drive(StreamingIntegrator(model), 12.0, 0.3, 2.0)
    assert (clock.time, clock.speed_mps, clock.steering_wheel_rad) == (
        full.time,
        full.speed_mps,
        full.steering_wheel_rad,
    )
    assert clock.yaw_rate_rad_per_s == full.yaw_rate_rad_per_s and full.pose != Pose()
    assert clock.pose == Pose() and clock.odometer_m == 0.0
    with pytest.raises(RuntimeError, match="CAN clock only"):
        clock.pose_at(clock.time)
    assert clock.feed(SpeedSample(clock.time + 1.0, 12.0)) is StepOutcome.GAP


@pytest.mark.parametrize(("detector", "tracks"), [("paper", True), ("consistency", False)])
def test_the_engine_integrates_a_pose_only_for_the_pipeline_that_reads_it(
    demo_profile, detector, tracks
):
    from canspoofd.core.engine import Engine

    assert Engine(profile=demo_profile, detector_name=detector).integrator.track_pose is tracks
