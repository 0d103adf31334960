import math
import struct
from dataclasses import replace

import pytest

from canspoofd.core.decode import FrameDecoder, encode_speed_and_steering, load_dbc
from canspoofd.errors import DbcError, FrameRejected
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import SpeedSample, SteeringSample
from conftest import PROFILES, RAV4, require_shared_data


def _frames(profile, **values):
    db = load_dbc(profile.dbc_path)
    return encode_speed_and_steering(db, profile, **values)


def test_speed_units_to_mps(demo_profile):
    decoder = FrameDecoder(demo_profile)
    frame_id, data = _frames(demo_profile, speed_mps=25.0)
    sample = decoder.decode(frame_id, data, 12.5)
    assert isinstance(sample, SpeedSample) and sample.time == 12.5
    assert sample.speed_mps == pytest.approx(25.0, abs=0.01 / 3.6)


@pytest.mark.parametrize("positive,sign", [("left", 1.0), ("right", -1.0)])
def test_steering_sign_is_left_positive(positive, sign, tmp_path):
    text = (
        (PROFILES / "demo.toml")
        .read_text()
        .replace('positive = "left"', f'positive = "{positive}"')
    )
    text = text.replace('dbc = "canspoofd_demo.dbc"', f'dbc = "{PROFILES / "canspoofd_demo.dbc"}"')
    path = tmp_path / "p.toml"
    path.write_text(text)
    profile = load_profile(path)
    db = load_dbc(profile.dbc_path)
    message = db.get_message_by_name("STEERING_WHEEL")
    data = message.encode({"STEER_ANGLE": 90.0, "STEER_RATE": 0, "COUNTER": 0})
    sample = FrameDecoder(profile).decode(message.frame_id, data, 1.0)
    assert isinstance(sample, SteeringSample)
    assert sample.steering_wheel_rad == pytest.approx(sign * math.pi / 2, abs=1e-3)


def test_unknown_id_and_wrong_dlc_are_rejected(demo_profile):
    decoder = FrameDecoder(demo_profile)
    with pytest.raises(FrameRejected) as info:
        decoder.decode(0x7FF, b"\0" * 8, 1.0)
    assert info.value.reason == "unknown_id"
    frame_id, data = _frames(demo_profile, speed_mps=3.0)
    with pytest.raises(FrameRejected) as info:
        decoder.decode(frame_id, data[:3], 1.0)
    assert info.value.reason == "wrong_dlc"


def test_can_filters_cover_exactly_the_profile_messages(demo_profile):
    filters = FrameDecoder(demo_profile).can_filters()
    assert sorted(f["can_id"] for f in filters) == [390, 500]
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in filters)


def test_real_rav4_log_decodes_to_plausible_speeds():
    require_shared_data()
    from canspoofd.sources.logs import FrameRecord, read_can_log

    profile = load_profile(PROFILES / "toyota_rav4_2018.toml")
    decoder = FrameDecoder(profile)
    speeds, wheel = [], []
    for record in read_can_log(RAV4 / "can0.log"):
        assert isinstance(record, FrameRecord)
        try:
            sample = decoder.decode(record.frame_id, record.data, record.time)
        except FrameRejected as exc:
            assert exc.reason == "unknown_id"
            continue
        (speeds if isinstance(sample, SpeedSample) else wheel).append(sample)
    kmh = [s.speed_mps * 3.6 for s in speeds]
    assert len(speeds) > 2000 and len(wheel) > 4000
    assert 28 < min(kmh) < 31 and 71 < max(kmh) < 75
    # Highway: the wheel stays within a few degrees of centre.
    assert max(abs(math.degrees(s.steering_wheel_rad)) for s in wheel) < 10


# Speed as IEEE 754 singles (the coarse value plus a fine part), steering as a scaled double in a
# 29-bit message (0x80000000 marks the ID extended in DBC text), so hostile bytes reach NaN and inf.
FLOAT_DBC = """VERSION ""

NS_ :

BS_:

BU_: ECU

BO_ 500 SPEED_F: 8 ECU
 SG_ SPEED : 0|32@1- (1,0) [0|0] "km/h" ECU
 SG_ FINE : 32|32@1- (1,0) [0|0] "km/h" ECU

BO_ 2147484058 STEER_X: 8 ECU
 SG_ ANGLE : 0|64@1- (10,0) [0|0] "deg" ECU

SIG_VALTYPE_ 500 SPEED : 1;
SIG_VALTYPE_ 500 FINE : 1;
SIG_VALTYPE_ 2147484058 ANGLE : 2;
"""


FLOAT_PROFILE = """
[vehicle]
name = "float car"
wheelbase_m = 2.7
steering_ratio = 12.4

[can]
dbc = "float.dbc"

[can.speed]
message = "SPEED_F"
signal = "SPEED"
add = ["FINE"]
unit = "km/h"

[can.steering]
message = "STEER_X"
signal = "ANGLE"
unit = "deg"
positive = "left"
"""


def write_float_profile(directory):
    """The float car's DBC and profile, written to ``directory``; its profile loaded."""
    (directory / "float.dbc").write_text(FLOAT_DBC)
    (directory / "float.toml").write_text(FLOAT_PROFILE)
    return load_profile(directory / "float.toml")


@pytest.fixture
def float_profile(tmp_path):
    return write_float_profile(tmp_path)


@pytest.mark.parametrize(
    "speed,fine", [(math.nan, 0.0), (math.inf, 0.0), (3e38, 3e38), (math.inf, -math.inf)]
)
def test_non_finite_float_signals_are_undecodable(float_profile, speed, fine):
    decoder = FrameDecoder(float_profile)
    data = struct.pack("<ff", speed, fine)
    if math.isfinite(speed + fine):  # two finite singles whose sum is finite: a sample
        assert math.isfinite(decoder.decode(500, data, 1.0).speed_mps)
        return
    with pytest.raises(FrameRejected) as info:
        decoder.decode(500, data, 1.0)
    assert info.value.reason == "undecodable"


def test_a_scaled_double_that_overflows_is_undecodable(float_profile):
    decoder = FrameDecoder(float_profile)
    assert decoder.decode(
        0x19A, struct.pack("<d", 9.0), 1.0, is_extended=True
    ).steering_wheel_rad == pytest.approx(math.radians(90.0))
    with pytest.raises(FrameRejected) as info:
        decoder.decode(0x19A, struct.pack("<d", 1e308), 1.0, is_extended=True)  # times 10 is inf
    assert info.value.reason == "undecodable"


def test_a_frame_in_the_other_id_format_is_not_the_message(float_profile, demo_profile):
    """Issue 9: an extended 0x000001F4 was decoded as the 11-bit speed message 0x1F4."""
    frame_id, data = _frames(demo_profile, speed_mps=25.0)
    with pytest.raises(FrameRejected) as info:
        FrameDecoder(demo_profile).decode(frame_id, data, 1.0, is_extended=True)
    assert info.value.reason == "unknown_id" and "29-bit" in str(info.value)
    with pytest.raises(FrameRejected) as info:  # and the other way round: STEER_X is 29-bit only
        FrameDecoder(float_profile).decode(0x19A, struct.pack("<d", 9.0), 1.0, is_extended=False)
    assert info.value.reason == "unknown_id"
    assert FrameDecoder(float_profile).can_filters()[1] == {
        "can_id": 0x19A,
        "can_mask": 0x1FFFFFFF,
        "extended": True,
    }


@pytest.mark.parametrize("time", [math.nan, math.inf, -math.inf])
def test_a_non_finite_stamp_is_time_invalid(demo_profile, time):
    frame_id, data = _frames(demo_profile, speed_mps=25.0)
    with pytest.raises(FrameRejected) as info:
        FrameDecoder(demo_profile).decode(frame_id, data, time)
    assert info.value.reason == "time_invalid"


def test_a_misspelt_message_or_signal_is_named_with_the_closest_in_the_dbc(demo_profile):
    speed = replace(demo_profile.speed, message="VEHICLE_SPED")
    with pytest.raises(DbcError, match=r"'VEHICLE_SPED' is not in the DBC, among its \d+ messages"):
        FrameDecoder(replace(demo_profile, speed=speed))
    with pytest.raises(DbcError, match="did you mean 'VEHICLE_SPEED'"):
        FrameDecoder(replace(demo_profile, speed=speed))
    steering = replace(demo_profile.steering, signal="STEER_ANGEL")
    with pytest.raises(
        DbcError,
        match=r"'STEER_ANGEL' is not in message 'STEERING_WHEEL' \(did you mean 'STEER_ANGLE'",
    ):
        FrameDecoder(replace(demo_profile, steering=steering))
