"""--vehicle presets from opendbc: every brand's DBC loads and its mapped signals exist (as
opendbc's own parser reads them), the CLI lists them, a profile file overrides a preset key by
key, and the real RAV4 drive replays on the preset as on the bundled profile."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from canspoofd.cli import main
from canspoofd.core.decode import FrameDecoder, load_dbc
from canspoofd.errors import ProfileError
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import load_drive
from canspoofd.vehicles import presets as presets_module
from canspoofd.vehicles.presets import MAPPINGS, find_preset, presets, vehicle_profile
from conftest import PROFILES, RAV4, require_shared_data

pytest.importorskip("opendbc")

BRANDS = (
    "toyota",
    "honda",
    "hyundai",
    "volkswagen",
    "ford",
    "gm",
    "nissan",
    "mazda",
    "subaru",
    "tesla",
)
CANSPOOFD = Path(sys.executable).with_name("canspoofd")


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path_factory, monkeypatch):
    """The presets' DBC files go to a cache of the test run's own, not the user's ~/.cache."""
    monkeypatch.delenv("CACHE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "cache"))


def one_per_dbc():
    """A platform of every mapped DBC (and Subaru's angle variant), the tests' parameters."""
    seen: dict[tuple[str, str], str] = {}
    for preset in presets():
        seen.setdefault((preset.dbc, preset.mapping.steering.message), preset.platform)
    return sorted(seen.values())


@pytest.mark.parametrize("brand", BRANDS)
def test_every_brand_has_presets(brand):
    assert any(p.brand == brand for p in presets())


@pytest.mark.parametrize("platform", one_per_dbc())
def test_the_dbc_loads_and_the_mapped_signals_are_opendbc_s(platform):
    from opendbc.can.dbc import DBC

    preset = find_preset(platform)
    profile = vehicle_profile(platform)
    assert profile.calibrated == frozenset()  # a spec sheet
    assert (profile.wheelbase_m, profile.steering_ratio) == (
        preset.wheelbase_m,
        preset.steering_ratio,
    )
    assert 1.5 < profile.wheelbase_m < 4.0 and 8.0 < profile.steering_ratio < 25.0
    FrameDecoder(profile)  # binds the message and every signal, or raises DbcError
    ours = load_dbc(profile.dbc_path, strict=False)
    theirs = DBC(preset.dbc)  # opendbc's own parser of the whole DBC
    for spec in (profile.speed, profile.steering):
        message = ours.get_message_by_name(spec.message)
        reference = theirs.name_to_msg[spec.message]
        assert message.frame_id == reference.address
        for name in (*spec.signals, *([spec.sign] if spec.sign else [])):
            signal = message.get_signal_by_name(name)
            ref = reference.sigs[name]
            assert (signal.start, signal.length, signal.is_signed) == (
                ref.start_bit,
                ref.size,
                ref.is_signed,
            )
            assert (signal.scale, signal.offset) == (ref.factor, ref.offset)


def test_the_dbc_is_written_once_under_the_cache_and_holds_only_the_two_messages():
    first = vehicle_profile("TOYOTA_RAV4").dbc_path
    assert first.is_relative_to(Path(os.environ["XDG_CACHE_HOME"]))
    stamp = first.stat().st_mtime_ns
    assert vehicle_profile("TOYOTA_COROLLA_TSS2").dbc_path != first  # another DBC, another file
    assert vehicle_profile("TOYOTA_RAV4").dbc_path == first and first.stat().st_mtime_ns == stamp
    names = [m.name for m in load_dbc(first, strict=False).messages]
    assert names == ["SPEED", "STEER_ANGLE_SENSOR"]


def test_every_mapping_is_used_by_a_platform():
    used = {p.dbc for p in presets()}
    assert set(MAPPINGS) <= used


def test_tesla_reads_positive_right_and_vw_sign_magnitude():
    tesla = vehicle_profile("TESLA_MODEL_3").steering
    assert tesla.positive == "right" and tesla.scale < 0
    mqb = vehicle_profile("VOLKSWAGEN_GOLF_MK7").steering
    assert mqb.sign == "LWI_VZ_Lenkradwinkel"


def test_unknown_platform_says_what_is_close():
    with pytest.raises(ProfileError, match="TOYOTA_RAV4"):
        find_preset("TOYOTA_RAV")


def test_without_opendbc_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "opendbc.car.values", None)  # import raises ImportError
    with pytest.raises(ProfileError, match=r"pip install 'canspoofd\[opendbc\]'"):
        presets_module.presets()


def test_a_profile_file_overrides_the_preset_key_by_key(tmp_path):
    overlay = tmp_path / "car.toml"
    overlay.write_text(
        "[vehicle]\nsteering_ratio = 15.5\ncalibrated = ['steering_ratio']\n"
        "[can.steering]\npositive = 'right'\n[estimator]\ngps_course = 'derived'\n"
    )
    preset = vehicle_profile("TOYOTA_RAV4")
    profile = vehicle_profile("TOYOTA_RAV4", overlay)
    assert profile.steering_ratio == 15.5 and preset.steering_ratio == 16.88
    assert profile.wheelbase_m == preset.wheelbase_m  # not in the file: the preset's
    assert profile.calibrated == frozenset({"steering_ratio"})
    assert profile.steering.positive == "right"
    assert profile.steering.add == preset.steering.add == ("STEER_FRACTION",)
    assert profile.estimator.gps_course == "derived"
    # A table naming another message replaces the preset's whole: no STEER_FRACTION carried over.
    overlay.write_text("[can.steering]\nmessage = 'STEER_ANGLE_SENSOR'\nsignal = 'STEER_ANGLE'\n")
    with pytest.raises(ProfileError, match="unit"):
        vehicle_profile("TOYOTA_RAV4", overlay)


def test_vehicles_lists_platform_wheelbase_ratio_and_dbc(capsys):
    assert main(["vehicles", "--brand", "toyota"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:5] == ["platform", "brand", "wheelbase_m", "steering_ratio", "dbc"]
    rav4 = next(line.split() for line in lines if line.startswith("TOYOTA_RAV4 "))
    assert rav4[1:5] == ["toyota", "2.650", "16.88", "toyota_new_mc_pt_generated"]
    assert all(line.split()[1] == "toyota" for line in lines[1:])


def replay_events(tmp_path: Path, name: str, *options: str) -> list[dict]:
    out = tmp_path / f"{name}.jsonl"
    args = ["replay", "--can", str(RAV4 / "can0.log"), "--gps", str(RAV4 / "gps.nmea")]
    subprocess.run(
        [str(CANSPOOFD), *args, *options, "--quiet", "--events", str(out)], check=True, timeout=300
    )
    return [json.loads(line) for line in out.read_text().splitlines()]


def without_names(events: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in ("profile", "vehicle")} for e in events]


@pytest.mark.slow
def test_the_real_rav4_drive_on_the_preset_decodes_and_alarms_as_on_the_bundled_profile(tmp_path):
    require_shared_data()
    bundled = load_profile(PROFILES / "toyota_rav4_2018.toml")
    preset = vehicle_profile("TOYOTA_RAV4")
    # The same samples from every frame of the drive.
    drive_bundled = load_drive(bundled, RAV4 / "can0.log", RAV4 / "gps.nmea")
    drive_preset = load_drive(preset, RAV4 / "can0.log", RAV4 / "gps.nmea")
    assert drive_preset.samples == drive_bundled.samples and len(drive_preset.samples) > 7000
    reference = replay_events(
        tmp_path, "bundled", "--profile", str(PROFILES / "toyota_rav4_2018.toml")
    )
    alone = replay_events(tmp_path, "preset", "--vehicle", "TOYOTA_RAV4")
    alarms = ("spoofing_detected", "gps_lost")
    assert (
        [e for e in alone if e["event"] in alarms]
        == [e for e in reference if e["event"] in alarms]
        == []
    )
    assert alone[-1]["counts"]["speed_samples"] == reference[-1]["counts"]["speed_samples"]
    # What the bundled profile adds for this drive is comma2k19's course (the bearing between
    # fixes): with that one key over the preset, the events are the bundled profile's.
    overlay = tmp_path / "comma2k19.toml"
    overlay.write_text("[estimator]\ngps_course = 'derived'\n")
    both = replay_events(tmp_path, "both", "--vehicle", "TOYOTA_RAV4", "--profile", str(overlay))
    assert without_names(both) == without_names(reference)


def test_live_takes_the_preset_and_a_profile_over_it(tmp_path):
    from canspoofd.cli import build_parser
    from canspoofd.commands.live import config_from_args

    overlay = tmp_path / "car.toml"
    overlay.write_text("[vehicle]\nwheelbase_m = 2.7\n")
    live = ["--iface", "vcan0", "--gps", "gpsd://", "--alert-socket", "none"]
    args = build_parser().parse_args([*live, "--vehicle", "toyota_rav4", "--profile", str(overlay)])
    config = config_from_args(args)
    assert config.gps == "gpsd://" and config.profile.wheelbase_m == 2.7
    assert config.profile.steering_ratio == 16.88 and config.profile.speed.message == "SPEED"


def test_replay_without_a_profile_or_a_vehicle_is_a_one_line_error(capsys):
    assert main(["replay", "--can", "x.log", "--gps", "x.nmea"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--profile PATH" in err and "--vehicle PLATFORM" in err
