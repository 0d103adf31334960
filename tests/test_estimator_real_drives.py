"""The estimator on a car it was not built on: the IDF commute car's first drive, its profile a
spec sheet's (../shared/data, skipped when absent)."""

from __future__ import annotations

import math

import pytest

from canspoofd.core.engine import Engine
from canspoofd.model.events import Calibration
from canspoofd.model.profile import load_profile
from canspoofd.offline.gps_offset import estimate_gps_offset
from canspoofd.offline.replay import load_drive, replay_drive
from conftest import IDF

pytestmark = pytest.mark.slow

DRIVE = "20210215_072115"
# `canspoofd calibrate --no-noise` on this drive's first 600 s, fixes moved by the data's README
# lead (docs/design.md: spec sheet against calibrate): another estimator of the same figure.
CALIBRATE_RATIO = 13.55


@pytest.fixture(scope="module")
def replayed():
    if not (IDF / DRIVE / "can0.log.gz").exists():
        pytest.skip(f"the IDF drives are not at {IDF}")
    profile = load_profile(IDF / "idf.toml")
    drive = load_drive(profile, IDF / DRIVE / "can0.log.gz", IDF / DRIVE / "gps.nmea")
    offset = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
    )
    engine = Engine(profile=profile, detector_name="consistency")
    events = replay_drive(engine, drive.with_gps_offset(offset.offset_s))
    return profile, engine, events


def test_a_spec_sheet_profile_is_uncalibrated_and_learns_the_car(replayed):
    profile, engine, events = replayed
    assert profile.calibrated == frozenset()
    calibrations = [e for e in events if isinstance(e, Calibration) and e.source == "estimator"]
    assert calibrations
    last = calibrations[-1].figures
    # The learned ratio agrees with calibrate's, within the two estimators' spread on this car.
    assert last["steering_ratio"].value == pytest.approx(CALIBRATE_RATIO, rel=0.1)
    assert {"steering_ratio", "speed_scale"} <= set(calibrations[-1].converged)
    # The steering's 3.7 deg steps were found on the bus (a 0.15 deg/bit signal).
    resolution = engine.pipeline.estimator.resolution.resolution_rad
    assert math.degrees(resolution) == pytest.approx(3.75, abs=0.2)
