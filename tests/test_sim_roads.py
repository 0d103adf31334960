"""sim.roads: the centre line of straights and arcs in closed form, and the speed planned on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from canspoofd.sim.roads import (
    BRAKE_PLAN_MPS2,
    LAT_ACCEL_HIGHWAY_MPS2,
    LAT_ACCEL_URBAN_MPS2,
    PATH_DS_M,
    Piece,
    build_route,
    route_from_pieces,
)


def test_a_straight_is_a_line_along_its_heading():
    heading = math.radians(30.0)
    route = route_from_pieces([Piece(100.0, 0.0, 10.0)], [], [], heading, 2.5)
    assert np.diff(route.s_m) == pytest.approx(PATH_DS_M)
    assert route.x_m == pytest.approx(route.s_m * math.cos(heading), abs=1e-9)
    assert route.y_m == pytest.approx(route.s_m * math.sin(heading), abs=1e-9)
    assert set(route.heading_rad.tolist()) == {heading}
    assert route.s_m[-1] == pytest.approx(100.0, abs=PATH_DS_M)


def test_an_arc_has_constant_radius_and_heading_rate_one_over_r():
    radius = 40.0
    route = route_from_pieces(
        [Piece(20.0, 0.0, 10.0), Piece(radius * math.pi, 1.0 / radius, 10.0)], [], [], 0.0, 2.5
    )
    on_arc = route.curvature_per_m > 0.0
    # A left turn from heading east at (20, 0): the centre is R to the north.
    cx, cy = 20.0, radius
    distance = np.hypot(route.x_m[on_arc] - cx, route.y_m[on_arc] - cy)
    assert distance == pytest.approx(radius, abs=1e-9)
    dheading_ds = np.diff(route.heading_rad[on_arc]) / np.diff(route.s_m[on_arc])
    assert dheading_ds == pytest.approx(1.0 / radius, rel=1e-9)
    # Half a circle: it ends heading west, 2 R north of where it began.
    assert route.heading_rad[-1] == pytest.approx(math.pi, abs=PATH_DS_M / radius)
    assert (route.x_m[-1], route.y_m[-1]) == pytest.approx((20.0, 2 * radius), abs=PATH_DS_M)


def test_planned_speed_respects_limit_lateral_acceleration_and_braking():
    radius, limit, a_lat = 20.0, 14.0, 2.5
    route = route_from_pieces(
        [
            Piece(200.0, 0.0, limit),
            Piece(radius * math.pi / 2, -1.0 / radius, limit),
            Piece(200.0, 0.0, limit),
        ],
        [],
        [],
        0.0,
        a_lat,
    )
    v = route.planned_speed_mps
    assert v.max() == pytest.approx(limit)
    on_arc = route.curvature_per_m != 0.0
    assert v[on_arc] == pytest.approx(math.sqrt(a_lat * radius))  # v = sqrt(a_lat R)
    # Braking ahead of the bend and at the end: v_i^2 <= v_{i+1}^2 + 2 b ds, and 0 at the end.
    assert np.all(v[:-1] ** 2 <= v[1:] ** 2 + 2 * BRAKE_PLAN_MPS2 * PATH_DS_M + 1e-9)
    assert v[-1] == 0.0
    assert route.initial_speed_mps == v[0]  # no stop: the car starts at the planned speed


def test_urban_grid_turns_a_right_angle_at_intersections():
    route = build_route("urban", np.random.default_rng(3), 3000.0)
    assert route.s_m[-1] >= 3000.0
    assert route.turns and {abs(t.angle_rad) for t in route.turns} == {math.pi / 2}
    # Straights run east, north, west or south; corners are 8-12 m arcs.
    straight = route.curvature_per_m == 0.0
    quarter = np.round(route.heading_rad[straight] / (math.pi / 2))
    assert route.heading_rad[straight] == pytest.approx(quarter * math.pi / 2, abs=1e-9)
    radii = 1.0 / np.abs(route.curvature_per_m[~straight])
    assert radii.min() >= 8.0 and radii.max() <= 12.0
    assert route.planned_speed_mps.max() <= 15.0
    assert np.all(
        route.planned_speed_mps[~straight] <= np.sqrt(LAT_ACCEL_URBAN_MPS2 * radii) + 1e-9
    )
    assert route.stops[0].s_m == 0.0 and route.initial_speed_mps == 0.0  # parked at a stop line


def test_highway_curves_are_gentle_and_fast():
    route = build_route("highway", np.random.default_rng(4), 10_000.0)
    degrees = [abs(math.degrees(t.angle_rad)) for t in route.turns]
    assert degrees and min(degrees) >= 8.0 and max(degrees) <= 30.0
    curved = route.curvature_per_m != 0.0
    radii = 1.0 / np.abs(route.curvature_per_m[curved])
    assert radii.min() >= 500.0 and radii.max() <= 1500.0
    assert not route.stops and route.initial_speed_mps >= 25.0
    assert np.all(route.planned_speed_mps[curved] <= np.sqrt(LAT_ACCEL_HIGHWAY_MPS2 * radii))


def test_same_seed_same_route():
    a = build_route("urban", np.random.default_rng(11), 2000.0)
    b = build_route("urban", np.random.default_rng(11), 2000.0)
    c = build_route("urban", np.random.default_rng(12), 2000.0)
    assert np.array_equal(a.x_m, b.x_m) and a.turns == b.turns and a.stops == b.stops
    assert len(a.x_m) != len(c.x_m) or not np.array_equal(a.x_m, c.x_m)
