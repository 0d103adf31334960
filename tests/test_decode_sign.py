"""Sign-magnitude steering (VW MQB's LWI_01): a magnitude signal and a sign bit of its own."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from canspoofd.core.decode import FrameDecoder, encode_speed_and_steering, load_dbc
from canspoofd.errors import DbcError, FrameRejected
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import SteeringSample

DBC = """VERSION ""
NS_ :
BS_:
BU_: LWI ESP
BO_ 134 LWI_01: 8 LWI
 SG_ LWI_Lenkradwinkel : 16|13@1+ (0.15,0) [0|1228.65] "deg" ESP
 SG_ LWI_VZ_Lenkradwinkel : 29|1@1+ (1,0) [0|1] "" ESP
 SG_ LWI_Spare : 30|2@1+ (1,0) [0|3] "" ESP
BO_ 253 ESP_21: 8 ESP
 SG_ ESP_v_Signal : 32|16@1+ (0.01,0) [0|655.35] "km/h" LWI
"""

PROFILE = """[vehicle]
name = "sign-magnitude car"
wheelbase_m = 2.7
steering_ratio = 15.0

[can]
dbc = "car.dbc"

[can.speed]
message = "ESP_21"
signal = "ESP_v_Signal"
unit = "km/h"

[can.steering]
message = "LWI_01"
signal = "LWI_Lenkradwinkel"
unit = "deg"
{sign}positive = "{positive}"
"""


def _profile(tmp_path, *, sign='sign = "LWI_VZ_Lenkradwinkel"\n', positive="left"):
    (tmp_path / "car.dbc").write_text(DBC)
    (tmp_path / "p.toml").write_text(PROFILE.format(sign=sign, positive=positive))
    return load_profile(tmp_path / "p.toml")


def _frame(db, magnitude_deg, sign_bit, spare=0):
    message = db.get_message_by_name("LWI_01")
    return message.frame_id, message.encode(
        {"LWI_Lenkradwinkel": magnitude_deg, "LWI_VZ_Lenkradwinkel": sign_bit, "LWI_Spare": spare}
    )


@pytest.mark.parametrize(
    "positive,bit,expected_deg",
    [("left", 0, 90.0), ("left", 1, -90.0), ("right", 0, -90.0), ("right", 1, 90.0)],
)
def test_the_sign_bit_flips_the_magnitude(tmp_path, positive, bit, expected_deg):
    profile = _profile(tmp_path, positive=positive)
    decoder, db = FrameDecoder(profile), load_dbc(profile.dbc_path)
    sample = decoder.decode(*_frame(db, 90.0, bit), 1.0)
    assert isinstance(sample, SteeringSample)
    assert math.degrees(sample.steering_wheel_rad) == pytest.approx(expected_deg)


def test_without_sign_the_bit_is_ignored(tmp_path):
    profile = _profile(tmp_path, sign="")
    decoder, db = FrameDecoder(profile), load_dbc(profile.dbc_path)
    sample = decoder.decode(*_frame(db, 90.0, 1), 1.0)
    assert isinstance(sample, SteeringSample)
    assert math.degrees(sample.steering_wheel_rad) == pytest.approx(90.0)


def test_a_sign_signal_not_in_the_message_is_named(tmp_path):
    with pytest.raises(DbcError, match=r"LWI_VZ_Lenkradwinkl.*did you mean 'LWI_VZ_Lenkradwinkel'"):
        FrameDecoder(_profile(tmp_path, sign='sign = "LWI_VZ_Lenkradwinkl"\n'))


def test_a_sign_signal_wider_than_a_bit_that_reads_2_is_undecodable(tmp_path):
    profile = _profile(tmp_path, sign='sign = "LWI_Spare"\n')
    decoder, db = FrameDecoder(profile), load_dbc(profile.dbc_path)
    with pytest.raises(FrameRejected) as info:
        decoder.decode(*_frame(db, 10.0, 0, spare=2), 1.0)
    assert info.value.reason == "undecodable"


@given(st.floats(min_value=-1228.0, max_value=1228.0))
def test_encode_then_decode_keeps_the_signed_angle(tmp_path_factory, angle_deg):
    profile = _profile(tmp_path_factory.mktemp("p"))
    decoder, db = FrameDecoder(profile), load_dbc(profile.dbc_path)
    frame_id, data = encode_speed_and_steering(
        db, profile, steering_wheel_rad=math.radians(angle_deg)
    )
    sample = decoder.decode(frame_id, data, 1.0)
    assert isinstance(sample, SteeringSample)
    assert math.degrees(sample.steering_wheel_rad) == pytest.approx(angle_deg, abs=0.076)
