import math

import pytest

from canspoofd.consistency import RUN, ConsistencyDetector, chi2_2dof_gate, normal_gate
from canspoofd.detector import Evidence, Verdict


def ev(t, *, distance=1.0, horizon=50.0, can=10.0, gps_speed=10.0, course=90.0, heading=0.0, hdop=1.0):
    return Evidence(time=t, distance_m=distance, horizon_m=horizon, can_speed_mps=can,
                    predicted_heading_rad=heading, gps_speed_mps=gps_speed, gps_course_deg=course, hdop=hdop,
                    fix_interval_s=0.2)


def test_gates_are_the_noise_quantiles():
    # chi-square(2) survival is exp(-x/2); a two-sided normal at 1e-7 is 5.33 sigma.
    assert math.exp(-chi2_2dof_gate(1e-7) / 2) == pytest.approx(1e-7)
    assert normal_gate(1e-7) == pytest.approx(5.33, abs=0.01)


def test_consistent_fixes_pass():
    det = ConsistencyDetector()
    assert all(det.update(ev(k * 0.2)) is Verdict.TRUSTED for k in range(200))


def test_a_jump_fires_the_position_test():
    det = ConsistencyDetector()
    for k in range(10):
        det.update(ev(k * 0.2))
    assert det.update(ev(2.0, distance=40.0)) is Verdict.DETECTED
    assert det.test == "position" and det.statistic > chi2_2dof_gate(1e-7)


def test_a_frozen_receiver_fires_the_speed_test_within_a_run():
    det = ConsistencyDetector()
    for k in range(10):
        det.update(ev(k * 0.2))
    verdicts = [det.update(ev(2.0 + k * 0.2, gps_speed=0.0)) for k in range(RUN)]
    assert Verdict.DETECTED in verdicts and det.test == "speed"


def test_a_course_the_other_way_fires_the_course_test():
    det = ConsistencyDetector()
    for k in range(10):
        det.update(ev(k * 0.2))
    verdicts = [det.update(ev(2.0 + k * 0.2, course=90.0 - 30.0)) for k in range(RUN)]  # 30 deg off
    assert Verdict.DETECTED in verdicts and det.test == "course"


def test_latched_until_thirty_seconds_of_consistency():
    det = ConsistencyDetector(clear_s=30.0)
    det.update(ev(0.0, distance=100.0))
    assert det.latched
    # Consistent again, but one bad fix at 20 s restarts the clock.
    verdicts = [det.update(ev(0.2 * k, distance=100.0 if k == 100 else 1.0)) for k in range(1, 240)]
    assert Verdict.CLEARED not in verdicts
    cleared = [det.update(ev(0.2 * k)) for k in range(240, 260)]
    assert cleared.count(Verdict.CLEARED) == 1 and not det.latched
