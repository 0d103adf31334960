import math

import numpy as np
import pytest

from canspoofd.model.geo import LocalFrame
from canspoofd.model.samples import GpsFix
from canspoofd.sim.attacks import RealTurn, find_turns, mirror_about_line, mirror_vector, spoof_turn


def test_mirror_about_the_road_line():
    # Road heading east through (10, 5): a point 3 m north of it lands 3 m south.
    x, y = mirror_about_line(np.array([14.0]), np.array([8.0]), 10.0, 5.0, 0.0)
    assert (float(x[0]), float(y[0])) == pytest.approx((14.0, 2.0))
    vx, vy = mirror_vector(np.array([1.0]), np.array([1.0]), math.pi / 2)  # about north
    assert (float(vx[0]), float(vy[0])) == pytest.approx((-1.0, 1.0))


def _l_shaped_track(turn_left: bool = True):
    """East for 60 s at 10 m/s, a 90-degree turn, then 60 s north (or south)."""
    frame = LocalFrame(42.3, -83.2)
    fixes, x, y, heading = [], 0.0, 0.0, 0.0
    for k in range(140):
        t = 1000.0 + k
        if 60 <= k < 70:
            heading += (1 if turn_left else -1) * math.pi / 20
        x += 10 * math.cos(heading)
        y += 10 * math.sin(heading)
        lat, lon = frame.to_latlon(x, y)
        fixes.append(GpsFix(t, lat, lon, 10.0, (90 - math.degrees(heading)) % 360))
    return frame, fixes


def test_find_turns_finds_the_turn_and_its_side():
    _, fixes = _l_shaped_track()
    turns = find_turns(fixes)
    assert len(turns) == 1
    assert 1058.0 <= turns[0].start_time <= 1061.0
    assert turns[0].turn_deg == pytest.approx(90.0, abs=10.0)
    assert turns[0].line_heading_rad == pytest.approx(0.0, abs=0.05)


def test_spoofed_track_turns_the_other_way():
    frame, fixes = _l_shaped_track()
    turn = find_turns(fixes)[0]
    spoofed = spoof_turn(fixes, turn)
    assert spoofed[:59] == fixes[:59]
    # Mirrored about the eastward road line through where the attack began.
    start = next(f for f in fixes if f.time >= turn.start_time)
    _, y0 = frame.to_xy(start.lat_deg, start.lon_deg)
    for real, fake in zip(fixes[80:], spoofed[80:]):
        rx, ry = frame.to_xy(real.lat_deg, real.lon_deg)
        fx, fy = frame.to_xy(fake.lat_deg, fake.lon_deg)
        assert fx == pytest.approx(rx, abs=0.5) and fy == pytest.approx(2 * y0 - ry, abs=0.5)
        assert fake.course_deg == pytest.approx(180.0 - real.course_deg, abs=0.5)


def test_turn_after_the_drive_changes_nothing():
    _, fixes = _l_shaped_track()
    assert spoof_turn(fixes, RealTurn(5000.0, 0.0, 90.0)) == fixes
