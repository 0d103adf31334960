import math

import numpy as np
import pytest

from canspoofd.core.kinematics import Pose
from canspoofd.core.paper.reconstruction import Epoch, Reconstructor, fit_rigid
from canspoofd.model.profile import Reconstruction


def test_fit_rigid_recovers_rotation_and_translation():
    rng = np.random.default_rng(3)
    src = rng.uniform(-50, 50, size=(40, 2))
    angle, t = math.radians(37.0), np.array([12.0, -7.5])
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    dst = src @ rot.T + t
    fit = fit_rigid(src, dst)
    assert fit.rotation_rad == pytest.approx(angle)
    assert (fit.tx_m, fit.ty_m) == pytest.approx((12.0, -7.5))
    only_t = fit_rigid(src, dst + 1.0, rotation_rad=angle)
    assert (only_t.tx_m, only_t.ty_m) == pytest.approx((13.0, -6.5))


def _straight(rec, t_end, rotation=0.0, offset=(100.0, 50.0), speed=10.0, rate=5.0):
    c, s = math.cos(rotation), math.sin(rotation)
    for k in range(int(t_end * rate) + 1):
        t = k / rate
        dr = (speed * t, 0.0)
        gps = (c * dr[0] - s * dr[1] + offset[0], s * dr[0] + c * dr[1] + offset[1])
        rec.align(t)
        rec.add_trusted(Epoch(t, dr[0], dr[1], speed * t, *gps))


def test_window_is_lagged_and_maps_dr_to_gps():
    cfg = Reconstruction(anchor_lag_s=4.0, align_window_s=5.0, min_align_travel_m=15.0)
    rec = Reconstructor(cfg)
    _straight(rec, 30.0, rotation=math.radians(60))
    rec.align(30.2)
    predicted = rec.predict(Pose(302.0, 0.0, 0.0))
    assert predicted is not None
    assert predicted.x_m == pytest.approx(100 + 302 * math.cos(math.radians(60)))
    assert predicted.y_m == pytest.approx(50 + 302 * math.sin(math.radians(60)))
    assert predicted.heading_rad == pytest.approx(math.radians(60))


def test_no_transform_before_the_window_has_travel():
    rec = Reconstructor(
        Reconstruction(anchor_lag_s=4.0, align_window_s=5.0, min_align_travel_m=15.0)
    )
    _straight(rec, 3.0)  # nothing is 4 s old yet
    assert rec.align(3.2) is None and rec.predict(Pose()) is None


def test_standing_still_keeps_the_rotation():
    rec = Reconstructor(
        Reconstruction(anchor_lag_s=2.0, align_window_s=5.0, min_align_travel_m=15.0)
    )
    _straight(rec, 20.0, rotation=math.radians(-30))
    stop = (100 + 200 * math.cos(-math.pi / 6), 50 + 200 * math.sin(-math.pi / 6))

    def stand(k):  # stopped: DR stands still, GPS jitters around the stop
        t = 20.2 + k * 0.2
        rec.add_trusted(
            Epoch(t, 200.0, 0.0, 200.0, stop[0] + 0.5 * (-1) ** k, stop[1] + 0.3 * (-1) ** (k // 2))
        )
        return rec.align(t + 0.2)

    for k in range(40):  # long enough for the window to hold only the stop
        stand(k)
    rotation = rec.transform.rotation_rad
    for k in range(40, 80):
        stand(k)
    assert rec.transform.rotation_rad == rotation
    assert rec.predict(Pose(200.0, 0.0, 0.0)).x_m == pytest.approx(stop[0], abs=0.5)


def test_freeze_keeps_the_transform_and_drops_unvetted_fixes():
    rec = Reconstructor(
        Reconstruction(anchor_lag_s=4.0, align_window_s=5.0, min_align_travel_m=15.0)
    )
    _straight(rec, 30.0)
    before = rec.align(30.0)
    rec.freeze(30.0)
    # Fixes after the freeze pull north: the frozen transform must not follow them.
    for k in range(100):
        t = 30.2 + 0.2 * k
        rec.add_trusted(Epoch(t, 10 * t, 0.0, 10 * t, 100 + 10 * t, 50 + 3.0 * k))
        assert rec.align(t) == before
    rec.thaw()
    assert rec.align(50.0) != before  # window [41, 46] holds the new fixes
    # The fixes of the last anchor_lag_s before the freeze were dropped.
    assert all(not (26.0 < e.time <= 30.0) for e in rec._trusted)
