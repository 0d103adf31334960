import math

import numpy as np
import pytest

from canspoofd.model.geo import LocalFrame
from canspoofd.model.samples import GpsFix
from canspoofd.sim.attacks import (
    AttackWindow,
    RealTurn,
    attack_window,
    delay_fixes,
    drift_fixes,
    find_turns,
    freeze_fixes,
    jump_fixes,
    mirror_about_line,
    mirror_vector,
    reported_epochs,
    spoof_fixes,
    spoof_turn,
    track_heading_rad,
)
from canspoofd.sim.config import AttackKind, AttackSpec
from canspoofd.sim.driver import STEP_S, Truth
from canspoofd.sim.roads import Piece, route_from_pieces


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
    for real, fake in zip(fixes[80:], spoofed[80:], strict=True):
        rx, ry = frame.to_xy(real.lat_deg, real.lon_deg)
        fx, fy = frame.to_xy(fake.lat_deg, fake.lon_deg)
        assert fx == pytest.approx(rx, abs=0.5) and fy == pytest.approx(2 * y0 - ry, abs=0.5)
        assert fake.course_deg == pytest.approx(180.0 - real.course_deg, abs=0.5)


def test_turn_after_the_drive_changes_nothing():
    _, fixes = _l_shaped_track()
    assert spoof_turn(fixes, RealTurn(5000.0, 0.0, 90.0)) == fixes


# -- attacks on recorded fixes: closed forms on the L-shaped track's eastward minute -------------

ONSET = 1020.0


def _offsets(frame: LocalFrame, real: GpsFix, fake: GpsFix) -> tuple[float, float]:
    rx, ry = frame.to_xy(real.lat_deg, real.lon_deg)
    fx, fy = frame.to_xy(fake.lat_deg, fake.lon_deg)
    return fx - rx, fy - ry


def test_recorded_jump_moves_every_fix_from_onset_30_m_left_of_the_heading():
    frame, fixes = _l_shaped_track()
    assert track_heading_rad(fixes, ONSET, frame) == pytest.approx(0.0, abs=1e-9)  # east
    spoofed = jump_fixes(fixes, ONSET)
    assert spoofed[:20] == fixes[:20] and len(spoofed) == len(fixes)
    for real, fake in zip(fixes[20:], spoofed[20:], strict=True):
        # Left of east is north, on the turn too: the direction is the heading's at onset.
        assert _offsets(frame, real, fake) == pytest.approx((0.0, 30.0), abs=1e-6)
        assert (fake.time, fake.speed_mps, fake.course_deg) == (
            real.time,
            real.speed_mps,
            real.course_deg,
        )
    ended = jump_fixes(fixes, ONSET, end=ONSET + 10.0)
    assert ended[30:] == fixes[30:] and ended[20:30] == spoofed[20:30]


def test_recorded_drift_grows_1_m_per_second_left_with_its_velocity():
    frame, fixes = _l_shaped_track()
    spoofed = drift_fixes(fixes, ONSET)
    assert spoofed[:20] == fixes[:20]
    for real, fake in zip(fixes[20:40], spoofed[20:40], strict=True):
        assert _offsets(frame, real, fake) == pytest.approx((0.0, real.time - ONSET), abs=1e-6)
        # 10 m/s east plus 1 m/s north.
        assert fake.speed_mps == pytest.approx(math.hypot(10.0, 1.0))
        assert fake.course_deg == pytest.approx(90.0 - math.degrees(math.atan2(1.0, 10.0)))


def test_recorded_freeze_repeats_the_last_fix_before_onset():
    _, fixes = _l_shaped_track()
    spoofed = freeze_fixes(fixes, ONSET)
    assert spoofed[:20] == fixes[:20]
    last = fixes[19]
    for real, fake in zip(fixes[20:], spoofed[20:], strict=True):
        assert (fake.lat_deg, fake.lon_deg, fake.course_deg) == (
            last.lat_deg,
            last.lon_deg,
            last.course_deg,
        )
        assert fake.time == real.time and fake.speed_mps == 0.0


def test_recorded_delay_reports_the_fix_3_s_earlier():
    _, fixes = _l_shaped_track()
    spoofed = delay_fixes(fixes, ONSET)
    assert spoofed[:20] == fixes[:20]
    for k in range(20, len(fixes)):
        earlier, fake = fixes[k - 3], spoofed[k]
        assert (fake.lat_deg, fake.lon_deg, fake.speed_mps, fake.course_deg) == (
            earlier.lat_deg,
            earlier.lon_deg,
            earlier.speed_mps,
            earlier.course_deg,
        )
        assert fake.time == fixes[k].time
    # Between fixes: the track interpolated, 2.5 s back is halfway between the fixes 2 and 3 s back.
    half = delay_fixes(fixes, ONSET, delay_s=2.5)[20]
    assert half.lon_deg == pytest.approx((fixes[17].lon_deg + fixes[18].lon_deg) / 2, abs=1e-12)


def test_recorded_dropout_withholds_30_s_of_fixes():
    _, fixes = _l_shaped_track()
    kept = spoof_fixes("dropout", fixes, ONSET)
    assert [f.time for f in kept] == [f.time for f in fixes if not ONSET <= f.time < ONSET + 30]
    assert kept == [f for f in fixes if f in kept]  # the others untouched
    assert spoof_fixes("jump", fixes, ONSET) == jump_fixes(fixes, ONSET, jump_m=30.0)


# -- attacks on a simulated drive: closed forms on a car driving east at 10 m/s -----------------


def _east_then_north(turn_at_s: float = 1e9) -> Truth:
    """10 m/s east along y = 0, then (from ``turn_at_s``) north, turning on the spot."""
    t = np.arange(0.0, 60.0 + STEP_S / 2, STEP_S)
    east = np.minimum(t, turn_at_s)
    north = np.maximum(t - turn_at_s, 0.0)
    heading = np.where(t < turn_at_s, 0.0, math.pi / 2)
    zero = 0 * t
    return Truth(t, 10 * east, 10 * north, heading, 10 + zero, zero, 10 * t, zero)


EPOCHS = np.arange(0.0, 60.0, 0.2)


def _window(kind: AttackKind, **detail: float) -> AttackWindow:
    return AttackWindow(kind, 20.0, 50.0, dict(detail))


def test_no_attack_reports_the_truth():
    truth = _east_then_north()
    r = reported_epochs(EPOCHS, truth, AttackSpec(), None)
    assert r.x_m == pytest.approx(10 * EPOCHS) and r.y_m == pytest.approx(0 * EPOCHS)
    assert r.east_mps == pytest.approx(10 + 0 * EPOCHS) and r.valid.all() and not r.frozen.any()


def test_jump_and_drift_go_left_of_the_heading_at_onset():
    truth, on = _east_then_north(), (EPOCHS >= 20.0) & (EPOCHS < 50.0)
    jump = reported_epochs(
        EPOCHS, truth, AttackSpec("jump", jump_m=30.0), _window("jump", heading_at_onset_rad=0.0)
    )
    assert jump.y_m == pytest.approx(np.where(on, 30.0, 0.0)) and jump.x_m == pytest.approx(
        10 * EPOCHS
    )
    drift = reported_epochs(
        EPOCHS,
        truth,
        AttackSpec("drift", drift_mps=2.0),
        _window("drift", heading_at_onset_rad=0.0),
    )
    assert drift.y_m == pytest.approx(np.where(on, 2.0 * (EPOCHS - 20.0), 0.0))
    assert drift.north_mps == pytest.approx(np.where(on, 2.0, 0.0))  # Doppler agrees


def test_delay_and_push_report_the_truth_shifted_in_time():
    truth, on = _east_then_north(), (EPOCHS >= 20.0) & (EPOCHS < 50.0)
    delay = reported_epochs(EPOCHS, truth, AttackSpec("delay", delay_s=5.0), _window("delay"))
    assert delay.x_m == pytest.approx(np.where(on, 10 * (EPOCHS - 5.0), 10 * EPOCHS))
    push = reported_epochs(EPOCHS, truth, AttackSpec("push", delay_s=3.0), _window("push"))
    assert push.x_m == pytest.approx(np.where(on, 10 * (EPOCHS + 3.0), 10 * EPOCHS))


def test_turn_mirrors_the_true_turn_about_the_road_line():
    truth, on = _east_then_north(turn_at_s=30.0), (EPOCHS >= 20.0) & (EPOCHS < 50.0)
    r = reported_epochs(EPOCHS, truth, AttackSpec("turn"), _window("turn", line_heading_rad=0.0))
    # The car turns left (north) at x = 300 m; the spoofed track turns right (south).
    true_y = truth.at(EPOCHS, "y_m")
    assert r.y_m == pytest.approx(np.where(on, -true_y, true_y))
    assert r.x_m == pytest.approx(truth.at(EPOCHS, "x_m"))
    after = on & (EPOCHS > 30.0)
    assert r.north_mps[after] == pytest.approx(-10.0 + 0 * EPOCHS[after])


def test_freeze_and_dropout_mark_their_epochs():
    truth, on = _east_then_north(), (EPOCHS >= 20.0) & (EPOCHS < 50.0)
    freeze = reported_epochs(EPOCHS, truth, AttackSpec("freeze"), _window("freeze"))
    assert np.array_equal(freeze.frozen, on) and freeze.valid.all()
    dropout = reported_epochs(EPOCHS, truth, AttackSpec("dropout"), _window("dropout"))
    assert np.array_equal(dropout.valid, ~on) and not dropout.frozen.any()


def test_attack_window_bounds():
    truth = _east_then_north()
    route = route_from_pieces([Piece(700.0, 0.0, 10.0)], [], [], 0.0, 2.5)
    assert attack_window(AttackSpec(), truth, route, 60.0) is None
    dropout = attack_window(AttackSpec("dropout", start_s=10.0, dropout_s=8.0), truth, route, 60.0)
    assert dropout is not None and (dropout.start_s, dropout.end_s) == (10.0, 18.0)
    jump = attack_window(AttackSpec("jump", start_s=40.0, duration_s=100.0), truth, route, 60.0)
    assert jump is not None and jump.end_s == 60.0  # held to the drive
    assert jump.detail == {"heading_at_onset_rad": 0.0}
    with pytest.raises(ValueError, match="no turn"):
        attack_window(AttackSpec("turn", start_s=5.0), truth, route, 60.0)  # a road without bends
