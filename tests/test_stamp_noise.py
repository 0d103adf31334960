"""The fix stamps' timing noise against the receiver's own grid of epochs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from canspoofd.learn.commission import commission
from canspoofd.learn.stamp_noise import MAX_TIME_SIGMA_S, measure_stamp_noise, with_stamp_noise
from canspoofd.offline.replay import load_drive
from conftest import FIXTURES


def grid(seconds, rate_hz, *, offset_s=0.3, rate_error=0.0, missing=(), gap=None):
    """Epoch stamps of a receiver at ``rate_hz`` seen through a clock ``rate_error`` fast,
    ``offset_s`` late, with the epochs ``missing`` and those of ``gap`` (start, end) left out."""
    n = np.arange(int(seconds * rate_hz))
    t = 1e9 + offset_s + n / rate_hz * (1.0 + rate_error)
    keep = ~np.isin(n, list(missing))
    if gap is not None:
        keep &= ~((n / rate_hz >= gap[0]) & (n / rate_hz < gap[1]))
    return t[keep]


@pytest.mark.parametrize("rate_hz", [1.0, 10.0])
def test_stamps_on_the_receivers_epochs_have_no_timing_noise(rate_hz):
    """A constant latency and a clock 100 ppm fast over an hour (0.36 s, 3.6 periods at 10 Hz)
    are the grid's, not noise; nor are missed fixes and a logger's 8 s gap."""
    t = grid(3600, rate_hz, rate_error=1e-4, missing=(5, 6, 100), gap=(600, 608))
    noise = measure_stamp_noise(t)
    assert noise is not None and noise.measured_s < 1e-6 and noise.sigma_s == 0.0
    assert noise.period_s == pytest.approx(1.0 / rate_hz, rel=2e-4)


def test_white_jitter_is_measured_through_gaps():
    rng = np.random.default_rng(1)
    t = grid(2400, 1.0, missing=range(300, 2400, 97), gap=(1000, 1008))
    noise = measure_stamp_noise(t + rng.normal(0.0, 0.05, len(t)))
    assert noise is not None and noise.sigma_s == pytest.approx(0.05, rel=0.1)


def test_a_late_stamp_does_not_shift_the_epochs_after_it():
    """0.3 s late, then on time, then 0.3 s early: intervals of 1.3, 0.7 and 0.7 s. Counted
    interval by interval (rounded: 1, 1, 1) that holds, but 0.45 s late then 0.45 s early (1.45,
    0.1: 1 and 0) would put every later stamp a period off its grid."""
    t = grid(600, 1.0)
    t[100] += 0.3
    t[102] -= 0.3
    t[300] += 0.45
    t[301] -= 0.45
    noise = measure_stamp_noise(t)
    assert noise is not None
    expected = np.sqrt((2 * 0.3**2 + 2 * 0.45**2) / len(t))
    assert noise.measured_s == pytest.approx(expected, rel=0.05)


def test_a_loggers_steps_count_as_noise():
    """The IDF logger's stamps step a quarter of a second early for tens of fixes at a time: the
    filter's latency, learned over minutes, does not follow them, so they are the noise."""
    t = grid(2000, 1.0)
    for start in range(100, 2000, 200):
        t[start : start + 20] -= 0.25
    noise = measure_stamp_noise(t)
    assert noise is not None
    # A tenth of the stamps 0.25 s off: rms 0.25 sqrt(0.1 * 0.9) about their mean.
    assert noise.sigma_s == pytest.approx(0.25 * np.sqrt(0.09), rel=0.05)


def test_past_the_cap_the_figure_is_the_cap_and_says_so():
    rng = np.random.default_rng(2)
    t = grid(600, 1.0)
    noise = measure_stamp_noise(t + rng.normal(0.0, 0.2, len(t)))
    assert noise is not None and noise.sigma_s == MAX_TIME_SIGMA_S and noise.capped
    assert noise.measured_s == pytest.approx(0.2, rel=0.1)


def test_stamps_rounded_down_to_the_millisecond_are_not_capped():
    """A simulator's stamps, a few microseconds off their grid, are kept as 0 s: rounded to the
    millisecond, not cut at the cap (calibrate would warn of false alarms from this logger)."""
    t = grid(120, 5.0) + np.tile([0.0, 4e-6], 300)
    noise = measure_stamp_noise(t)
    assert noise is not None and noise.sigma_s == 0.0 and noise.measured_s > 0.0
    assert not noise.capped


def test_too_few_stamps_say_nothing(demo_profile):
    assert measure_stamp_noise(grid(30, 1.0)) is None
    assert with_stamp_noise(demo_profile, None) is demo_profile
    noise = measure_stamp_noise(grid(120, 1.0) + np.tile([0.0, 0.1], 60))
    timed = with_stamp_noise(demo_profile, noise)
    assert timed.estimator.gps_time_sigma_s == pytest.approx(0.05)
    assert timed.estimator.gps_white_sigma_m == demo_profile.estimator.gps_white_sigma_m


def test_commissioning_measures_the_drives_stamps(demo_profile):
    """A logger's jitter on a trusted drive reaches the commissioned profile's gates."""
    drive = load_drive(demo_profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea")
    rng = np.random.default_rng(3)
    jittered = replace(
        drive, fixes=[replace(f, time=f.time + rng.normal(0.0, 0.04)) for f in drive.fixes]
    )
    assert commission(demo_profile, drive, noise=False).estimator.gps_time_sigma_s == 0.0
    sigma_s = commission(demo_profile, jittered, noise=False).estimator.gps_time_sigma_s
    assert sigma_s == pytest.approx(0.04, rel=0.15)
