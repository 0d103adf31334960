"""sim.receiver: epochs on the NMEA time grid, and what the receiver prints of a known track."""

from __future__ import annotations

import math

import numpy as np
import pytest

from canspoofd.core.nmea import KNOTS_TO_MPS, NmeaParser
from canspoofd.errors import NmeaRejected
from canspoofd.model.geo import LocalFrame, course_to_heading_rad
from canspoofd.model.samples import GpsFix
from canspoofd.sim.attacks import ReportedEpochs
from canspoofd.sim.receiver import (
    GPS_BIAS_SIGMA_M,
    GPS_BIAS_TAU_S,
    GPS_WHITE_SIGMA_M,
    epochs,
    receive,
    solution_epochs,
)

START = 1767225600.0
FRAME = LocalFrame(42.3, -83.23)


def parse(lines: tuple[str, ...]) -> tuple[list[GpsFix], list[str]]:
    parser, fixes, rejected = NmeaParser(), [], []
    for line in lines:
        try:
            fix = parser.feed(line)
        except NmeaRejected as exc:
            rejected.append(exc.reason)
            continue
        if fix is not None:
            fixes.append(fix)
    return fixes, rejected


def test_epochs_sit_on_the_centisecond_grid():
    t = epochs(START + 0.003, 2.0, 5.0)
    assert t[0] == pytest.approx(0.007, abs=1e-6)  # the first whole centisecond after the start
    assert np.diff(t) == pytest.approx(0.2, abs=1e-6)
    assert len(t) == 10 and t[-1] < 2.0
    utc = START + 0.003 + t
    assert np.round(utc * 100.0) == pytest.approx(utc * 100.0, abs=1e-6)
    assert len(epochs(START, 10.0, 1.0)) == 10


def _eastward(n: int, rate_hz: float, speed_mps: float = 10.0) -> ReportedEpochs:
    t = np.arange(n) / rate_hz
    zero = np.zeros(n)
    ones = np.ones(n, dtype=bool)
    return ReportedEpochs(t, speed_mps * t, zero, speed_mps + zero, zero, ones, ~ones)


def test_without_noise_the_fixes_are_the_reported_track():
    reported = _eastward(50, 5.0)
    gps = receive(
        reported, FRAME, np.random.default_rng(1), start_time=START, rate_hz=5.0, noise_scale=0.0
    )
    fixes, rejected = parse(gps.lines)
    assert not rejected and len(gps.lines) == 100 and len(fixes) == 50
    assert [f.time for f in fixes] == pytest.approx((START + reported.time_s).tolist())
    for fix, x in zip(fixes, reported.x_m, strict=True):
        # ddmm.mmmmm: a minute's 1e-5 is 2 cm of latitude, 1.4 cm of longitude here.
        assert FRAME.to_xy(fix.lat_deg, fix.lon_deg) == pytest.approx((x, 0.0), abs=0.02)
        assert fix.speed_mps == pytest.approx(10.0, abs=0.005 * KNOTS_TO_MPS)
        assert course_to_heading_rad(fix.course_deg) == pytest.approx(0.0, abs=1e-3)
    assert np.array_equal(gps.x_m, reported.x_m) and gps.valid.all()


def test_no_fix_epochs_and_a_frozen_receiver():
    reported = _eastward(20, 1.0)
    valid = np.arange(20) < 15
    frozen = (np.arange(20) >= 5) & valid
    gps = receive(
        ReportedEpochs(
            reported.time_s,
            reported.x_m,
            reported.y_m,
            reported.east_mps,
            reported.north_mps,
            valid,
            frozen,
        ),
        FRAME,
        np.random.default_rng(2),
        start_time=START,
        rate_hz=1.0,
    )
    fixes, rejected = parse(gps.lines)
    assert rejected == ["no_fix"] * 10  # RMC V and GGA quality 0 for each of the last 5 epochs
    assert len(fixes) == 15
    held = fixes[4]
    assert all((f.lat_deg, f.lon_deg) == (held.lat_deg, held.lon_deg) for f in fixes[5:])
    assert all(f.speed_mps == 0.0 and f.course_deg == held.course_deg for f in fixes[5:])
    assert np.isnan(gps.x_m[15:]).all() and set(gps.x_m[5:15].tolist()) == {gps.x_m[4]}


def test_receiver_noise_is_gauss_markov_bias_plus_white():
    n = 6000
    reported = _eastward(n, 1.0, speed_mps=0.0)
    gps = receive(reported, FRAME, np.random.default_rng(3), start_time=START, rate_hz=1.0)
    fixes, _ = parse(gps.lines)
    error = np.array([FRAME.to_xy(f.lat_deg, f.lon_deg) for f in fixes])
    assert len(error) == n
    # Stationary: per axis sigma^2 = sigma_b^2 + sigma_w^2 (to the bias's few hundred
    # independent values); one step apart, 2 sigma_w^2 + 2 sigma_b^2 (1 - exp(-dt / tau)).
    total = math.hypot(GPS_BIAS_SIGMA_M, GPS_WHITE_SIGMA_M)
    assert error.std(axis=0) == pytest.approx([total, total], rel=0.2)
    step = math.sqrt(
        2 * GPS_WHITE_SIGMA_M**2 + 2 * GPS_BIAS_SIGMA_M**2 * (1 - math.exp(-1.0 / GPS_BIAS_TAU_S))
    )
    assert np.diff(error, axis=0).std(axis=0) == pytest.approx([step, step], rel=0.05)


def test_solution_epochs_hold_each_update_for_its_period():
    t = epochs(START, 3.0, 10.0)
    source = solution_epochs(t, 1.0)
    assert source.tolist() == [0] * 10 + [10] * 10 + [20] * 10
    assert solution_epochs(t, None).tolist() == list(range(30))
    assert solution_epochs(t, 10.0).tolist() == list(range(30))


def test_a_receiver_updating_slower_than_it_prints_repeats_each_position_time_advancing():
    reported = _eastward(40, 10.0)
    gps = receive(
        reported, FRAME, np.random.default_rng(4), start_time=START, rate_hz=10.0, update_hz=2.0
    )
    fixes, rejected = parse(gps.lines)
    assert not rejected and len(fixes) == 40
    assert np.diff([f.time for f in fixes]) == pytest.approx([0.1] * 39, abs=1e-6)
    positions = [(f.lat_deg, f.lon_deg) for f in fixes]
    assert len(set(positions)) == 8
    assert all(positions[k] == positions[k - k % 5] for k in range(40))
    assert all(fixes[k].speed_mps == fixes[k - k % 5].speed_mps for k in range(40))
    # The track records what was printed: the held solution's reported position.
    assert gps.x_m.tolist() == [reported.x_m[k - k % 5] for k in range(40)]


def test_a_position_only_receiver_leaves_speed_and_course_empty():
    reported = _eastward(10, 5.0)
    gps = receive(
        reported, FRAME, np.random.default_rng(5), start_time=START, rate_hz=5.0, position_only=True
    )
    fixes, rejected = parse(gps.lines)
    assert not rejected and len(fixes) == 10
    assert all(f.speed_mps is None and f.course_deg is None for f in fixes)
    # RMC fields 7 and 8, speed and course, are empty (not 0).
    assert all(line.split(",")[7:9] == ["", ""] for line in gps.lines[0::2])


def test_epochs_the_logger_did_not_record_print_nothing():
    reported = _eastward(10, 1.0)
    logged = np.arange(10) < 6
    gps = receive(
        reported, FRAME, np.random.default_rng(6), start_time=START, rate_hz=1.0, logged=logged
    )
    fixes, _ = parse(gps.lines)
    assert [f.time - START for f in fixes] == pytest.approx([0, 1, 2, 3, 4, 5])
    # The receiver ran on meanwhile: its track still has every epoch.
    assert len(gps.time_s) == 10 and gps.valid.all()
