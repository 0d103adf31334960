"""Spoofed GPS tracks: the geometry shared by the simulator and attacks on recorded drives.

The paper's attack: at an intersection the car turns one way and the spoofed
GPS the other, at the same speed. That is the true track mirrored about the
road line through the car where the turn begins:

    p' = p0 + 2 ((p - p0) . u) u - (p - p0)         u = (cos h, sin h), h the road heading
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from canspoofd.model.geo import LocalFrame, course_to_heading_rad, heading_to_course_deg, wrap_pi
from canspoofd.model.samples import GpsFix


def mirror_about_line(
    x: np.ndarray, y: np.ndarray, x0: float, y0: float, heading_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    ux, uy = math.cos(heading_rad), math.sin(heading_rad)
    dx, dy = x - x0, y - y0
    along = dx * ux + dy * uy
    return x0 + 2.0 * along * ux - dx, y0 + 2.0 * along * uy - dy


def mirror_vector(
    vx: np.ndarray, vy: np.ndarray, heading_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    ux, uy = math.cos(heading_rad), math.sin(heading_rad)
    along = vx * ux + vy * uy
    return 2.0 * along * ux - vx, 2.0 * along * uy - vy


MIN_TURN_SPEED_MPS = 2.0


@dataclass(frozen=True, slots=True)
class RealTurn:
    start_time: float  # where the mirrored track begins, just before the heading starts to change
    line_heading_rad: float  # the road heading before the turn
    turn_deg: float  # positive left


def find_turns(
    fixes: Sequence[GpsFix],
    *,
    min_turn_deg: float = 60.0,
    within_s: float = 15.0,
    onset_deg: float = 10.0,
    after_s: float = 20.0,
    before_end_s: float = 30.0,
) -> list[RealTurn]:
    """Turns of a recorded GPS track: at least ``min_turn_deg`` of heading change within ``within_s``.

    Turns in the first ``after_s`` seconds (the reconstruction is still anchoring) and the last
    ``before_end_s`` (too little drive left to see the attack) are skipped.
    """
    if len(fixes) < 5:
        return []
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    t = np.array([f.time for f in fixes])
    xy = np.array([frame.to_xy(f.lat_deg, f.lon_deg) for f in fixes])
    step = np.diff(xy, axis=0)
    # Below walking pace the fix-to-fix bearing is receiver noise, not the car's heading.
    moving = np.hypot(step[:, 0], step[:, 1]) > MIN_TURN_SPEED_MPS * np.diff(t)
    tt, heading = t[1:][moving], np.unwrap(np.arctan2(step[moving, 1], step[moving, 0]))
    turns: list[RealTurn] = []
    i = 0
    while i < len(tt):
        if tt[i] - t[0] < after_s:
            i += 1
            continue
        if t[-1] - tt[i] < before_end_s:
            break
        j = int(np.searchsorted(tt, tt[i] + within_s))
        change = np.abs(heading[i:j] - heading[i])
        if len(change) and np.max(change) >= math.radians(min_turn_deg):
            peak = int(np.argmax(change))
            # The turn begins after the last heading still near the old road's (one step back:
            # at 1 Hz that step may already hold a few degrees of the turn).
            still = np.nonzero(change[: peak + 1] < math.radians(onset_deg))[0]
            begin = max(i + int(still[-1]) - 1, i)
            whole = heading[begin : int(np.searchsorted(tt, tt[begin] + within_s))] - heading[begin]
            turns.append(
                RealTurn(
                    float(tt[begin]),
                    float(heading[begin]),
                    math.degrees(float(whole[np.argmax(np.abs(whole))])),
                )
            )
            i = int(np.searchsorted(tt, turns[-1].start_time + within_s))  # one attack per turn
        else:
            i += 1
    return turns


def spoof_turn(fixes: Sequence[GpsFix], turn: RealTurn) -> list[GpsFix]:
    """From the turn on, the recorded track mirrored: the car turns one way, GPS the other."""
    start = next((f for f in fixes if f.time >= turn.start_time), None)
    if start is None:
        return list(fixes)
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    x0, y0 = frame.to_xy(start.lat_deg, start.lon_deg)
    out: list[GpsFix] = []
    for fix in fixes:
        if fix.time < turn.start_time:
            out.append(fix)
            continue
        x, y = frame.to_xy(fix.lat_deg, fix.lon_deg)
        mx, my = mirror_about_line(np.array(x), np.array(y), x0, y0, turn.line_heading_rad)
        lat, lon = frame.to_latlon(float(mx), float(my))
        course = fix.course_deg
        if course is not None:
            mirrored = 2.0 * turn.line_heading_rad - course_to_heading_rad(course)
            course = heading_to_course_deg(wrap_pi(mirrored))
        out.append(replace(fix, lat_deg=lat, lon_deg=lon, course_deg=course))
    return out
