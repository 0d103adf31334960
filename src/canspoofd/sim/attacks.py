"""Spoofed GPS: what a spoofer makes the receiver compute, on simulated and on recorded drives.

A spoofer controls what the receiver computes, not the receiver's own noise:
the attacks here change the track at the receiver's epochs, before the
receiver (``sim.receiver``) adds its noise. Within the window,

    jump:    p + jump_m u_left              drift: p + drift_mps (t - t0) u_left (velocity too)
    delay:   the truth delay_s ago          push:  the truth delay_s ahead
    freeze:  the last fix before, speed 0   dropout: no fix at all

u_left being the unit vector left of the true heading at onset. The paper's
attack, ``turn``: at an intersection the car turns one way and the spoofed
GPS the other, at the same speed. That is the true track mirrored about the
road line through the car where the turn begins:

    p' = p0 + 2 ((p - p0) . u) u - (p - p0)         u = (cos h, sin h), h the road heading

On a recorded drive (``find_turns``, ``spoof_turn``) the same mirror is applied
to the recorded fixes from a turn found in the GPS track, and jump, drift,
freeze, delay and dropout (``spoof_fixes``) to the recorded fixes, the
recorded track standing in for the truth and its heading at onset for u_left.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, get_args

import numpy as np

from canspoofd.model.geo import LocalFrame, course_to_heading_rad, heading_to_course_deg, wrap_pi
from canspoofd.model.samples import GpsFix
from canspoofd.sim.config import AttackKind, AttackSpec
from canspoofd.sim.driver import Truth, lookahead_m
from canspoofd.sim.roads import Route


def mirror_about_line(
    x: np.ndarray, y: np.ndarray, x0: float, y0: float, heading_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points mirrored about the line through (x0, y0) along ``heading_rad``."""
    ux, uy = math.cos(heading_rad), math.sin(heading_rad)
    dx, dy = x - x0, y - y0
    along = dx * ux + dy * uy
    return x0 + 2.0 * along * ux - dx, y0 + 2.0 * along * uy - dy


def mirror_vector(
    vx: np.ndarray, vy: np.ndarray, heading_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """Vectors (velocities) mirrored about the direction ``heading_rad``."""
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
    """Turns of a recorded GPS track: ``min_turn_deg`` or more of heading change in ``within_s``.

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


# -- attacks on a simulated drive -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AttackWindow:
    kind: AttackKind
    start_s: float  # relative to the drive start; for `turn` when the mirrored turn begins
    end_s: float
    detail: dict[str, Any]


def attack_window(
    attack: AttackSpec, truth: Truth, route: Route, duration_s: float
) -> AttackWindow | None:
    """When the attack acts on this drive, and the geometry it fixed at onset."""
    if attack.kind == "none":
        return None
    start = attack.start_s
    detail: dict[str, Any] = {}
    if attack.kind == "turn":
        # The first bend whose approach starts after attack-start; mirror from just before
        # the car starts steering into it (pure pursuit looks L_d ahead), on the straight.
        for turn in route.turns:
            approach = (
                turn.s_start_m
                - lookahead_m(float(np.interp(turn.s_start_m, route.s_m, route.planned_speed_mps)))
                - 3.0
            )
            reached = np.nonzero(truth.progress_m >= approach)[0]
            if len(reached) and truth.time_s[reached[0]] >= attack.start_s:
                start = float(truth.time_s[reached[0]])
                i = int(np.searchsorted(route.s_m, turn.s_start_m))
                detail = {
                    "line_heading_rad": float(route.heading_rad[max(i - 1, 0)]),
                    "true_turn": "left" if turn.angle_rad > 0 else "right",
                    "true_turn_deg": round(math.degrees(turn.angle_rad), 2),
                }
                break
        else:
            raise ValueError(
                f"no turn of the route starts after --attack-start {attack.start_s} s: "
                "start the attack earlier or make the drive longer"
            )
    duration = attack.duration_s
    if attack.kind == "dropout" and duration is None:
        duration = attack.dropout_s
    end = duration_s if duration is None else min(start + duration, duration_s)
    if attack.kind in ("jump", "drift"):
        detail = {"heading_at_onset_rad": float(truth.at(start, "heading_rad"))}
    return AttackWindow(attack.kind, start, end, detail)


@dataclass(frozen=True)
class ReportedEpochs:
    """What the receiver computes at its epochs before its own noise: the truth, or the spoof."""

    time_s: np.ndarray  # relative to the drive start
    x_m: np.ndarray
    y_m: np.ndarray
    east_mps: np.ndarray
    north_mps: np.ndarray
    valid: np.ndarray  # False: no fix (dropout)
    frozen: np.ndarray  # True: the last fix repeated (freeze)


def _left_of(heading_rad: float) -> tuple[float, float]:
    return -math.sin(heading_rad), math.cos(heading_rad)


def reported_epochs(
    t: np.ndarray, truth: Truth, attack: AttackSpec, window: AttackWindow | None
) -> ReportedEpochs:
    """The truth at the epochs ``t``, with the attack applied inside its window."""
    x, y = truth.at(t, "x_m"), truth.at(t, "y_m")
    ve, vn = truth.ground_velocity(t)
    valid = np.ones(t.shape, dtype=bool)
    frozen = np.zeros(t.shape, dtype=bool)
    if window is not None:
        on = (t >= window.start_s) & (t < window.end_s)
        kind, t0 = window.kind, window.start_s
        if kind in ("jump", "drift"):
            ux, uy = _left_of(window.detail["heading_at_onset_rad"])
            if kind == "jump":
                x, y = x + on * attack.jump_m * ux, y + on * attack.jump_m * uy
            else:
                grow = on * attack.drift_mps * (t - t0)
                x, y = x + grow * ux, y + grow * uy
                # A careful spoofer keeps the Doppler velocity consistent with the drift.
                ve, vn = ve + on * attack.drift_mps * ux, vn + on * attack.drift_mps * uy
        elif kind in ("delay", "push"):
            # delay: the truth delay_s ago; push (the receiver's clock pushed forward): where the
            # car will be delay_s later.
            shift = attack.delay_s if kind == "push" else -attack.delay_s
            source = np.clip(t + shift, 0.0, truth.time_s[-1])
            sve, svn = truth.ground_velocity(source)
            x = np.where(on, truth.at(source, "x_m"), x)
            y = np.where(on, truth.at(source, "y_m"), y)
            ve, vn = np.where(on, sve, ve), np.where(on, svn, vn)
        elif kind == "turn":
            # Mirror about the road line through the car at onset.
            h = window.detail["line_heading_rad"]
            x0, y0 = float(truth.at(t0, "x_m")), float(truth.at(t0, "y_m"))
            mx, my = mirror_about_line(x, y, x0, y0, h)
            mve, mvn = mirror_vector(ve, vn, h)
            x, y = np.where(on, mx, x), np.where(on, my, y)
            ve, vn = np.where(on, mve, ve), np.where(on, mvn, vn)
        elif kind == "freeze":
            frozen = on
        elif kind == "dropout":
            valid = ~on
    return ReportedEpochs(t, x, y, ve, vn, valid, frozen)


# -- attacks on recorded fixes ----------------------------------------------------------------

# The attacks the cross-drive evaluation cuts into a recorded drive's fixes (``turn`` is
# ``spoof_turn`` at a turn ``find_turns`` found).
RecordedAttack = Literal["jump", "drift", "freeze", "delay", "dropout"]
RECORDED_ATTACKS: tuple[RecordedAttack, ...] = get_args(RecordedAttack)
# Below this the chord between two fixes points wherever the receiver's noise does.
MIN_HEADING_CHORD_M = 2.0


def track_heading_rad(fixes: Sequence[GpsFix], at: float, frame: LocalFrame) -> float:
    """The recorded track's heading at ``at``: the bearing from the last fix before it to the
    first one from it on, widened a fix each way until the chord is ``MIN_HEADING_CHORD_M`` long
    (a recorded course is not used: on many logs it is this very bearing)."""
    times = [f.time for f in fixes]
    after = min(bisect.bisect_left(times, at), len(fixes) - 1)
    before = max(after - 1, 0)
    while True:
        x0, y0 = frame.to_xy(fixes[before].lat_deg, fixes[before].lon_deg)
        x1, y1 = frame.to_xy(fixes[after].lat_deg, fixes[after].lon_deg)
        if math.hypot(x1 - x0, y1 - y0) >= MIN_HEADING_CHORD_M or (
            before == 0 and after == len(fixes) - 1
        ):
            return math.atan2(y1 - y0, x1 - x0)
        before, after = max(before - 1, 0), min(after + 1, len(fixes) - 1)


def _attacked(fix: GpsFix, onset: float, end: float | None) -> bool:
    return fix.time >= onset and (end is None or fix.time < end)


def _shifted(fix: GpsFix, frame: LocalFrame, dx_m: float, dy_m: float) -> GpsFix:
    x, y = frame.to_xy(fix.lat_deg, fix.lon_deg)
    lat, lon = frame.to_latlon(x + dx_m, y + dy_m)
    return replace(fix, lat_deg=lat, lon_deg=lon)


def jump_fixes(
    fixes: Sequence[GpsFix], onset: float, *, jump_m: float = 30.0, end: float | None = None
) -> list[GpsFix]:
    """Every fix from ``onset`` (to before ``end``) moved ``jump_m`` left of the track's heading
    at onset: p + jump_m u_left."""
    if not fixes:
        return []
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    ux, uy = _left_of(track_heading_rad(fixes, onset, frame))
    return [
        _shifted(f, frame, jump_m * ux, jump_m * uy) if _attacked(f, onset, end) else f
        for f in fixes
    ]


def drift_fixes(
    fixes: Sequence[GpsFix], onset: float, *, drift_mps: float = 1.0, end: float | None = None
) -> list[GpsFix]:
    """From ``onset``, p + drift_mps (t - onset) u_left, u_left left of the heading at onset; a
    recorded speed and course get the drift's velocity added, as a careful spoofer's would."""
    if not fixes:
        return []
    frame = LocalFrame(fixes[0].lat_deg, fixes[0].lon_deg)
    ux, uy = _left_of(track_heading_rad(fixes, onset, frame))
    out: list[GpsFix] = []
    for fix in fixes:
        if not _attacked(fix, onset, end):
            out.append(fix)
            continue
        grow = drift_mps * (fix.time - onset)
        moved = _shifted(fix, frame, grow * ux, grow * uy)
        if fix.speed_mps is not None and fix.course_deg is not None:
            heading = course_to_heading_rad(fix.course_deg)
            ve = fix.speed_mps * math.cos(heading) + drift_mps * ux
            vn = fix.speed_mps * math.sin(heading) + drift_mps * uy
            moved = replace(
                moved,
                speed_mps=math.hypot(ve, vn),
                course_deg=heading_to_course_deg(math.atan2(vn, ve)),
            )
        out.append(moved)
    return out


def freeze_fixes(
    fixes: Sequence[GpsFix], onset: float, *, end: float | None = None
) -> list[GpsFix]:
    """From ``onset``, the last fix before it repeated at every epoch (its own time and UTC kept),
    a recorded speed as 0, as the simulator's freeze."""
    last = next((f for f in reversed(fixes) if f.time < onset), None)
    if last is None:
        return list(fixes)
    still = replace(last, speed_mps=None if last.speed_mps is None else 0.0)
    return [
        replace(still, time=f.time, utc_time=f.utc_time) if _attacked(f, onset, end) else f
        for f in fixes
    ]


def delay_fixes(
    fixes: Sequence[GpsFix], onset: float, *, delay_s: float = 3.0, end: float | None = None
) -> list[GpsFix]:
    """From ``onset``, each epoch reports where the recorded track was ``delay_s`` earlier: the
    fixes bracketing t - delay_s interpolated linearly (exactly the earlier fix when one is
    there), its speed likewise and the earlier fix's course; before the first fix, the first."""
    times = [f.time for f in fixes]
    out: list[GpsFix] = []
    for fix in fixes:
        if not _attacked(fix, onset, end):
            out.append(fix)
            continue
        when = fix.time - delay_s
        i = bisect.bisect_right(times, when)
        if i == 0:
            a = b = fixes[0]
        else:
            a, b = fixes[i - 1], fixes[min(i, len(fixes) - 1)]
        w = (when - a.time) / (b.time - a.time) if b.time > a.time else 0.0
        w = min(max(w, 0.0), 1.0)
        speed = a.speed_mps
        if a.speed_mps is not None and b.speed_mps is not None:
            speed = a.speed_mps + w * (b.speed_mps - a.speed_mps)
        out.append(
            replace(
                fix,
                lat_deg=a.lat_deg + w * (b.lat_deg - a.lat_deg),
                lon_deg=a.lon_deg + w * (b.lon_deg - a.lon_deg),
                speed_mps=speed,
                course_deg=a.course_deg,
            )
        )
    return out


def dropout_fixes(
    fixes: Sequence[GpsFix], onset: float, *, dropout_s: float = 30.0
) -> list[GpsFix]:
    """No fix from ``onset`` to before ``onset + dropout_s``."""
    return [f for f in fixes if not onset <= f.time < onset + dropout_s]


def spoof_fixes(
    kind: RecordedAttack, fixes: Sequence[GpsFix], onset: float, *, end: float | None = None
) -> list[GpsFix]:
    """``kind`` at its default size (jump 30 m, drift 1 m/s, delay 3 s, dropout 30 s) from
    ``onset``; a dropout ends by itself, the others at ``end`` (None: never)."""
    if kind == "jump":
        return jump_fixes(fixes, onset, end=end)
    if kind == "drift":
        return drift_fixes(fixes, onset, end=end)
    if kind == "freeze":
        return freeze_fixes(fixes, onset, end=end)
    if kind == "delay":
        return delay_fixes(fixes, onset, end=end)
    return dropout_fixes(fixes, onset)
