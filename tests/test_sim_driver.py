"""sim.driver: the truth on roads whose answer is known (a line, a circle, a stop sign)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from canspoofd.core.kinematics import KinematicModel
from canspoofd.sim.driver import (
    ACCEL_MAX_MPS2,
    STEERING_RATE_MAX_RADPS,
    STEP_S,
    drive,
    lookahead_m,
)
from canspoofd.sim.roads import Piece, Stop, route_from_pieces

WHEELBASE_M, RATIO, OFFSET_RAD = 2.7, 12.4, math.radians(2.0)
CAR = KinematicModel(WHEELBASE_M, RATIO, OFFSET_RAD)


def test_on_a_straight_road_the_truth_is_a_line_at_the_planned_speed():
    route = route_from_pieces([Piece(600.0, 0.0, 10.0)], [], [], 0.0, 2.5)
    truth = drive(route, CAR, 40.0, np.random.default_rng(1))
    assert truth.time_s[-1] == pytest.approx(40.0) and np.diff(truth.time_s) == pytest.approx(
        STEP_S
    )
    # The driver's small corrections at the wheel stay centimetres off the line.
    assert np.abs(truth.y_m).max() < 0.2
    assert np.abs(truth.heading_rad).max() < math.radians(1.0)
    assert set(truth.speed_mps.tolist()) == {10.0}
    assert truth.x_m[-1] == pytest.approx(400.0, abs=0.01)  # 40 s at 10 m/s
    assert truth.progress_m == pytest.approx(truth.x_m, abs=0.01)
    # Wheels straight: the sensor reads the offset.
    assert np.median(truth.steering_wheel_rad) == pytest.approx(OFFSET_RAD, abs=math.radians(0.2))


def test_on_a_circle_the_heading_rate_is_speed_over_radius():
    radius = 50.0
    pieces = [Piece(50.0, 0.0, 8.0), Piece(2 * math.pi * radius, 1.0 / radius, 8.0)]
    route = route_from_pieces([*pieces, Piece(300.0, 0.0, 8.0)], [], [], 0.0, 2.5)
    truth = drive(route, CAR, 40.0, np.random.default_rng(2))
    rate = np.gradient(np.unwrap(truth.heading_rad), STEP_S)
    ground_speed = np.hypot(*truth.ground_velocity(truth.time_s))
    steady = (truth.progress_m > 90.0) & (truth.progress_m < 50.0 + 2 * math.pi * radius - 20.0)
    assert steady.sum() > 4000
    assert np.mean(rate[steady] / (ground_speed[steady] / radius)) == pytest.approx(1.0, abs=0.01)
    # On the circle: centre R north of where the arc begins; road wheels at atan(l / R).
    off_circle = np.hypot(truth.x_m[steady] - 50.0, truth.y_m[steady] - radius) - radius
    assert np.abs(off_circle).max() < 0.2
    assert np.mean(truth.road_wheel_rad[steady]) == pytest.approx(
        math.atan(WHEELBASE_M / radius), abs=math.radians(0.05)
    )
    # The wheel sensor reads the road wheel angle through the ratio, plus the offset.
    assert truth.steering_wheel_rad[steady] == pytest.approx(
        RATIO * truth.road_wheel_rad[steady] + OFFSET_RAD, abs=1e-9
    )


def test_the_car_stops_at_stop_signs_for_their_dwell():
    stops = [Stop(0.0, 1.0), Stop(100.0, 2.0)]
    route = route_from_pieces([Piece(300.0, 0.0, 10.0)], stops, [], 0.0, 2.5)
    truth = drive(route, CAR, 40.0, np.random.default_rng(3))
    stopped = truth.speed_mps == 0.0
    assert stopped.sum() * STEP_S == pytest.approx(3.0, abs=0.05)
    assert np.unique(np.round(truth.progress_m[stopped])).tolist() == [0.0, 100.0]
    assert np.diff(truth.speed_mps).max() / STEP_S <= ACCEL_MAX_MPS2 + 1e-9


def test_steering_is_rate_limited_and_lookahead_bounded():
    route = route_from_pieces([Piece(20.0, 0.0, 6.0), Piece(15.7, 0.1, 6.0)], [], [], 0.0, 2.5)
    truth = drive(route, CAR, 8.0, np.random.default_rng(4))
    wheel_rate = np.abs(np.diff(truth.steering_wheel_rad)) / STEP_S
    assert wheel_rate.max() <= STEERING_RATE_MAX_RADPS + 1e-9
    assert [lookahead_m(v) for v in (0.0, 10.0, 100.0)] == pytest.approx([5.0, 10.0, 30.0])


def test_same_seed_same_truth():
    route = route_from_pieces([Piece(200.0, 0.0, 10.0)], [], [], 0.0, 2.5)
    a, b = (drive(route, CAR, 5.0, np.random.default_rng(9)) for _ in range(2))
    assert np.array_equal(a.y_m, b.y_m) and np.array_equal(
        a.steering_wheel_rad, b.steering_wheel_rad
    )
