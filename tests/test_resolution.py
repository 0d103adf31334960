"""The steering signal's resolution, measured where it dwells (core/estimator/resolution.py)."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from canspoofd.core.estimator.resolution import DWELL_SAMPLES, MIN_STEPS, ResolutionMeter


def _quantised_wheel(step_deg: float, seconds: float = 120.0, rate_hz: float = 100.0):
    """A driver's slow weaving, read through a sensor that resolves ``step_deg``."""
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        wheel = 40.0 * math.sin(2 * math.pi * t / 20.0) + 5.0 * math.sin(2 * math.pi * t / 3.1)
        yield math.radians(round(wheel / step_deg) * step_deg)


@pytest.mark.parametrize("step_deg", [0.1, 1.5, 3.7])
def test_the_step_of_a_quantised_signal_is_measured(step_deg):
    meter = ResolutionMeter()
    for value in _quantised_wheel(step_deg):
        meter.feed(value)
    assert math.degrees(meter.resolution_rad) == pytest.approx(step_deg, rel=0.02)
    assert meter.sigma_rad == pytest.approx(meter.resolution_rad / math.sqrt(12))


def test_nothing_is_claimed_before_enough_level_changes():
    meter = ResolutionMeter()
    levels = [math.radians(3.7 * k) for k in range(MIN_STEPS - 1)]
    for level in levels:
        for _ in range(DWELL_SAMPLES):
            meter.feed(level)
    assert meter.resolution_rad == 0.0


def test_a_signal_that_never_holds_a_level_has_no_measured_step():
    meter = ResolutionMeter()
    for k in range(10_000):
        meter.feed(math.radians(0.001 * k))
    assert meter.resolution_rad == 0.0


@given(st.lists(st.floats(min_value=-10.0, max_value=10.0), max_size=500))
def test_any_input_gives_a_finite_bounded_step(values):
    meter = ResolutionMeter()
    for value in values:
        meter.feed(value)
    assert 0.0 <= meter.resolution_rad <= math.radians(20.0)
