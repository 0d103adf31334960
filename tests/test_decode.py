import math

import pytest

from canspoofd.decode import FrameDecoder, encode_speed_and_steering, load_dbc
from canspoofd.errors import FrameRejected
from canspoofd.profile import load_profile
from canspoofd.samples import SpeedSample, SteeringSample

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
    text = (PROFILES / "demo.toml").read_text().replace('positive = "left"', f'positive = "{positive}"')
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
