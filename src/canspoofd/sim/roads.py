"""Roads for synthetic drives: a centre line and the speed a driver plans on it.

A route is a chain of straights and constant-curvature arcs, sampled every
``PATH_DS_M``. The planned speed is bounded by the street's limit, by a
lateral acceleration limit in bends (v <= sqrt(a_lat / |kappa|)) and by
comfortable braking ahead of them (a backward pass, v_i <= sqrt(v_{i+1}^2 + 2 b ds)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

RoadKind = Literal["urban", "highway"]
SCENARIOS: tuple[RoadKind, ...] = get_args(RoadKind)
PATH_DS_M = 0.25
# Lateral acceleration drivers accept in turns; 2.5 m/s^2 puts a 10 m
# intersection corner at 5 m/s, the speed drivers actually take it at.
LAT_ACCEL_URBAN_MPS2 = 2.5
LAT_ACCEL_HIGHWAY_MPS2 = 2.0
# Comfortable braking (urban driving studies put it at 2-3 m/s^2).
BRAKE_PLAN_MPS2 = 2.0


@dataclass(frozen=True, slots=True)
class Piece:
    """A straight (curvature 0) or a constant-curvature arc of the road."""

    length_m: float
    curvature_per_m: float  # positive turns left
    speed_limit_mps: float


@dataclass(frozen=True, slots=True)
class Stop:
    s_m: float
    dwell_s: float


@dataclass(frozen=True, slots=True)
class Turn:
    """A bend of the route: an intersection corner (urban) or a curve (highway)."""

    s_start_m: float
    s_end_m: float
    angle_rad: float  # positive = left


@dataclass(frozen=True)
class Route:
    """The road centre line sampled every PATH_DS_M, and the speed the driver plans on it."""

    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    curvature_per_m: np.ndarray
    planned_speed_mps: np.ndarray
    stops: tuple[Stop, ...]
    turns: tuple[Turn, ...]
    initial_speed_mps: float


def _urban_pieces(
    rng: np.random.Generator, length_m: float
) -> tuple[list[Piece], list[Stop], list[Turn], float]:
    """A grid of streets 100-200 m apart; at each intersection go straight or turn.

    Street spacings are drawn the first time the route reaches them, so the
    grid is unbounded and still the same for a given seed.
    """
    coords: list[dict[int, float]] = [{0: 0.0}, {0: 0.0}]  # x of N-S streets, y of E-W streets
    steps = ((1, 0), (0, 1), (-1, 0), (0, -1))  # E, N, W, S: heading = index * 90 deg
    cell = [0, 0]
    direction = 0
    pieces: list[Piece] = []
    stops = [Stop(0.0, float(rng.uniform(1.0, 2.0)))]  # parked at a stop line when the log starts
    turns: list[Turn] = []
    s = 0.0
    consumed = 0.0  # block length already used by the corner arc at its start
    straight_run = 0
    while s < length_m:
        axis = 0 if steps[direction][0] else 1
        sign = steps[direction][axis]
        here = cell[axis]
        there = here + sign
        if there not in coords[axis]:
            coords[axis][there] = coords[axis][here] + sign * float(rng.uniform(100.0, 200.0))
        block = abs(coords[axis][there] - coords[axis][here])
        cell[axis] = there
        # At the intersection ahead: mostly straight, but a few blocks at most before a turn.
        draw = rng.random()
        if straight_run >= 3:
            action = 1 if draw < 0.5 else -1
        else:
            action = 0 if draw < 0.45 else (1 if draw < 0.725 else -1)
        radius = float(rng.uniform(8.0, 12.0)) if action else 0.0
        limit = float(rng.uniform(12.0, 15.0))
        straight = block - consumed - radius
        pieces.append(Piece(straight, 0.0, limit))
        s += straight
        if rng.random() < 0.2:  # a stop sign: the stop line is a little before the corner
            stops.append(Stop(s - (1.0 if action else 8.0), float(rng.uniform(1.5, 3.0))))
        if action:
            arc = radius * math.pi / 2.0
            pieces.append(Piece(arc, action / radius, limit))
            turns.append(Turn(s, s + arc, action * math.pi / 2.0))
            s += arc
            direction = (direction + action) % 4
            straight_run = 0
        else:
            straight_run += 1
        consumed = radius
    return pieces, stops, turns, 0.0


def _highway_pieces(
    rng: np.random.Generator, length_m: float
) -> tuple[list[Piece], list[Stop], list[Turn], float]:
    """Long straights and gentle curves (radius 500-1500 m, 8-30 deg), 25-30 m/s limits."""
    pieces: list[Piece] = []
    turns: list[Turn] = []
    heading0 = float(rng.uniform(-math.pi, math.pi))
    s = 0.0
    while s < length_m:
        limit = float(rng.uniform(25.0, 30.0))
        straight = float(rng.uniform(300.0, 900.0))
        pieces.append(Piece(straight, 0.0, limit))
        s += straight
        radius = float(rng.uniform(500.0, 1500.0))
        angle = math.radians(float(rng.uniform(8.0, 30.0))) * (1 if rng.random() < 0.5 else -1)
        arc = radius * abs(angle)
        pieces.append(Piece(arc, math.copysign(1.0 / radius, angle), limit))
        turns.append(Turn(s, s + arc, angle))
        s += arc
    return pieces, [], turns, heading0


def build_route(scenario: RoadKind, rng: np.random.Generator, length_m: float) -> Route:
    """A route of at least ``length_m`` for the scenario, the same for the same ``rng`` state."""
    if scenario == "urban":
        pieces, stops, turns, heading0 = _urban_pieces(rng, length_m)
        lat_accel = LAT_ACCEL_URBAN_MPS2
    else:
        pieces, stops, turns, heading0 = _highway_pieces(rng, length_m)
        lat_accel = LAT_ACCEL_HIGHWAY_MPS2
    return route_from_pieces(pieces, stops, turns, heading0, lat_accel)


def route_from_pieces(
    pieces: list[Piece],
    stops: list[Stop],
    turns: list[Turn],
    heading0: float,
    lat_accel_mps2: float,
) -> Route:
    """The pieces laid end to end from the origin, sampled every PATH_DS_M; the planned speed."""
    xs, ys, hs, ks, limits = (
        [0.0],
        [0.0],
        [heading0],
        [pieces[0].curvature_per_m],
        [pieces[0].speed_limit_mps],
    )
    x, y, h = 0.0, 0.0, heading0
    carry = 0.0  # distance into the current piece where its first sample falls
    for piece in pieces:
        u = np.arange(carry, piece.length_m, PATH_DS_M)[1 if carry == 0.0 else 0 :]
        k = piece.curvature_per_m
        if k == 0.0:
            px, py, ph = x + u * math.cos(h), y + u * math.sin(h), np.full(u.shape, h)
        else:  # exact arc
            ph = h + k * u
            px = x + (np.sin(ph) - math.sin(h)) / k
            py = y - (np.cos(ph) - math.cos(h)) / k
        xs.extend(px.tolist())
        ys.extend(py.tolist())
        hs.extend(ph.tolist())
        ks.extend([k] * len(u))
        limits.extend([piece.speed_limit_mps] * len(u))
        end = piece.length_m
        if k == 0.0:
            x, y = x + end * math.cos(h), y + end * math.sin(h)
        else:
            x, y = (
                x + (math.sin(h + k * end) - math.sin(h)) / k,
                y - (math.cos(h + k * end) - math.cos(h)) / k,
            )
            h = h + k * end
        last = float(u[-1]) if len(u) else carry - PATH_DS_M
        carry = last + PATH_DS_M - piece.length_m
    n = len(xs)
    s = np.arange(n) * PATH_DS_M
    curvature = np.array(ks)
    speed = np.minimum(
        np.array(limits), np.sqrt(lat_accel_mps2 / np.maximum(np.abs(curvature), 1e-9))
    )
    # Brake for bends in time: backward pass v_i <= sqrt(v_{i+1}^2 + 2 b ds); stop at the end.
    speed[-1] = 0.0
    for i in range(n - 2, -1, -1):
        speed[i] = min(speed[i], math.sqrt(speed[i + 1] ** 2 + 2.0 * BRAKE_PLAN_MPS2 * PATH_DS_M))
    initial = 0.0 if stops else float(speed[0])
    return Route(
        s,
        np.array(xs),
        np.array(ys),
        np.array(hs),
        curvature,
        speed,
        tuple(stops),
        tuple(turns),
        initial,
    )
