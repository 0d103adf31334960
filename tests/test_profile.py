import math
from pathlib import Path

import pytest

from canspoofd.core.decode import FrameDecoder
from canspoofd.errors import DbcError, ProfileError
from canspoofd.model.profile import load_profile, parse_profile, render_profile
from conftest import PROFILES


def _raw(**over):
    raw = {
        "vehicle": {"name": "t", "wheelbase_m": 2.7, "steering_ratio": 12.4},
        "can": {
            "dbc": str(PROFILES / "canspoofd_demo.dbc"),
            "speed": {"message": "VEHICLE_SPEED", "signal": "SPEED", "unit": "km/h"},
            "steering": {
                "message": "STEERING_WHEEL",
                "signal": "STEER_ANGLE",
                "unit": "deg",
                "positive": "left",
            },
        },
    }
    for path, value in over.items():
        table = raw
        *parents, key = path.split(".")
        for p in parents:
            table = table[p]
        table[key] = value
    return raw


def test_bundled_profiles_load():
    for path in PROFILES.glob("*.toml"):
        profile = load_profile(path)
        assert profile.dbc_path.exists(), path
        FrameDecoder(profile)


def test_missing_profile_says_what_to_do(tmp_path):
    with pytest.raises(ProfileError, match="does not exist: pass --profile"):
        load_profile(tmp_path / "nope.toml")


def test_invalid_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nname=")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(bad)


@pytest.mark.parametrize(
    "path,value,match",
    [
        ("vehicle.wheelbase_m", -1.0, "wheelbase_m must be positive"),
        ("vehicle.steering_ratio", "x", "steering_ratio' has the wrong type"),
        ("can.speed.unit", "furlong/fortnight", "unit 'furlong/fortnight' is not one of"),
        ("can.steering.positive", "up", "positive must be 'left' or 'right'"),
    ],
)
def test_invalid_values_name_the_key(path, value, match):
    with pytest.raises(ProfileError, match=match):
        parse_profile(_raw(**{path: value}), base_dir=Path("."))


def test_missing_key_is_named():
    raw = _raw()
    del raw["can"]["speed"]["signal"]
    with pytest.raises(ProfileError, match="missing key 'signal'"):
        parse_profile(raw, base_dir=Path("."))


@pytest.mark.parametrize(
    "path,value,match",
    [
        ("can.dbc", "/nonexistent/x.dbc", "DBC file /nonexistent/x.dbc does not exist"),
        ("can.speed.message", "NO_SUCH_MSG", "message 'NO_SUCH_MSG' is not in the DBC"),
        (
            "can.steering.signal",
            "NO_SUCH_SIG",
            "signal 'NO_SUCH_SIG' is not in message 'STEERING_WHEEL'",
        ),
    ],
)
def test_missing_dbc_items_fail_at_start_up(path, value, match):
    profile = parse_profile(_raw(**{path: value}), base_dir=Path("."))
    with pytest.raises(DbcError, match=match):
        FrameDecoder(profile)


def test_render_round_trips(tmp_path):
    profile = load_profile(PROFILES / "toyota_rav4_2018.toml").with_calibration(
        steering_ratio=15.5, steering_offset_deg=-1.25, regression_coeffs=(0.0, 0.02, 0.0, 1e-4)
    )
    out = tmp_path / "sub" / "p.toml"
    out.parent.mkdir()
    out.write_text(render_profile(profile, relative_to=out.parent))
    again = load_profile(out)
    assert again.dbc_path == profile.dbc_path
    assert again.steering_ratio == 15.5 and again.steering_offset_deg == -1.25
    assert again.regression_coeffs == (0.0, 0.02, 0.0, 1e-4)
    assert again.steering.add == ("STEER_FRACTION",) and again.dbc_strict is False
    assert math.isclose(again.steering_offset_rad, math.radians(-1.25))
    # The receiver's figures travel with the calibrated profile.
    assert again.estimator == profile.estimator and again.estimator.gps_course == "derived"


def test_estimator_section_is_validated():
    raw = _raw()
    raw["estimator"] = {"gps_course": "magnetometer"}
    with pytest.raises(ProfileError, match="gps_course must be one of doppler, derived, none"):
        parse_profile(raw, base_dir=Path("."))
    raw["estimator"] = {"gps_white_sigma": 1.0}
    with pytest.raises(ProfileError, match="gps_white_sigma"):
        parse_profile(raw, base_dir=Path("."))


@pytest.mark.parametrize(
    "path,value,message",
    [
        (
            "vehicle.wheelbase",
            2.7,
            "unknown key 'wheelbase' in [vehicle] (did you mean 'wheelbase_m'?)",
        ),
        (
            "can.steering.sigal",
            "LWI_VZ_Lenkradwinkel",
            "unknown key 'sigal' in [can.steering] (did you mean 'signal'?)",
        ),
        ("can.speed.positive", "left", "unknown key 'positive' in [can.speed]"),
        ("reconstruction", {"anchor_lag": 3.0}, "'anchor_lag' in [reconstruction]"),
        ("vehicles", {}, "unknown key 'vehicles' in the top level (did you mean 'vehicle'?)"),
        ("vehicle.colour", "red", "'colour' in [vehicle] (it may hold name, wheelbase_m,"),
    ],
)
def test_an_unknown_key_is_named_with_its_table_and_the_closest_key(path, value, message):
    with pytest.raises(ProfileError) as info:
        parse_profile(_raw(**{path: value}), base_dir=Path("."))
    assert message in str(info.value)


def test_every_unknown_key_is_named_at_once(tmp_path):
    text = (PROFILES / "demo.toml").read_text()
    text = text.replace("wheelbase_m = 2.7", "wheelbase = 2.7")
    text = text.replace('positive = "left"', 'positive = "left"\nsigal = "STEER_SIGN"')
    (tmp_path / "canspoofd_demo.dbc").write_bytes((PROFILES / "canspoofd_demo.dbc").read_bytes())
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(ProfileError) as info:
        load_profile(tmp_path / "p.toml")
    assert str(info.value).startswith(
        f"{tmp_path / 'p.toml'}: unknown key 'wheelbase' in [vehicle]"
    )
    assert "unknown key 'sigal' in [can.steering]" in str(info.value)


def test_a_rendered_profile_holds_only_known_keys(tmp_path):
    for path in PROFILES.glob("*.toml"):
        out = tmp_path / path.name
        out.write_text(render_profile(load_profile(path), relative_to=tmp_path))
        assert load_profile(out).name == load_profile(path).name


@pytest.mark.parametrize(
    "value,figures",
    [
        (True, {"steering_ratio", "steering_offset_deg", "speed_scale"}),
        (False, set()),
        (["speed_scale", "steering_offset_deg"], {"speed_scale", "steering_offset_deg"}),
    ],
)
def test_calibrated_says_which_figures_were_measured(value, figures):
    profile = parse_profile(_raw(**{"vehicle.calibrated": value}), base_dir=Path("."))
    assert profile.calibrated == figures


def test_a_profile_that_does_not_say_is_uncalibrated_and_gets_the_wide_priors():
    profile = parse_profile(_raw(), base_dir=Path("."))
    cfg = profile.estimator
    assert profile.calibrated == frozenset()
    assert profile.priors.gain_sigma == cfg.uncalibrated_gain_sigma > cfg.gain_sigma
    assert profile.priors.offset_sigma_deg == cfg.uncalibrated_offset_sigma_deg
    assert profile.priors.speed_scale_sigma == cfg.uncalibrated_speed_scale_sigma
    partly = parse_profile(_raw(**{"vehicle.calibrated": ["speed_scale"]}), base_dir=Path("."))
    assert partly.priors.speed_scale_sigma == cfg.speed_scale_sigma
    assert partly.priors.gain_sigma == cfg.uncalibrated_gain_sigma


@pytest.mark.parametrize("value", ["yes", ["steering_rato"], 1])
def test_a_bad_calibrated_is_a_profile_error(value):
    with pytest.raises(ProfileError, match="calibrated"):
        parse_profile(_raw(**{"vehicle.calibrated": value}), base_dir=Path("."))


@pytest.mark.parametrize("value", [True, False, ["speed_scale"]])
def test_calibrated_survives_a_render(tmp_path, value):
    profile = parse_profile(_raw(**{"vehicle.calibrated": value}), base_dir=Path("."))
    (tmp_path / "p.toml").write_text(render_profile(profile, relative_to=tmp_path))
    assert load_profile(tmp_path / "p.toml").calibrated == profile.calibrated
