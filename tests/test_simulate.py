"""canspoofd simulate: determinism, CAN rates and encoding, NMEA validity, attack geometry."""

from __future__ import annotations

import itertools
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from canspoofd.cli import main
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.nmea import NmeaParser
from canspoofd.errors import NmeaRejected
from canspoofd.model.geo import LocalFrame, course_to_heading_rad, wrap_pi
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import GpsFix, SpeedSample
from canspoofd.offline.candump import write_candump
from canspoofd.sim.can_traffic import SPEED_SENSOR_MIN_MPS
from canspoofd.sim.simulate import AttackSpec, SimConfig, SimulatedDrive, simulate
from canspoofd.sources.logs import FrameRecord, read_candump, read_nmea_file

ROOT = Path(__file__).resolve().parents[1]
PROFILE_PATH = ROOT / "dbc" / "demo.toml"
START = 1767225600.0


@pytest.fixture(scope="module")
def profile():
    return load_profile(PROFILE_PATH)


def run(profile, **kwargs) -> SimulatedDrive:
    attack = kwargs.pop("attack", AttackSpec())
    return simulate(
        SimConfig(duration_s=kwargs.pop("duration_s", 40.0), attack=attack, **kwargs), profile
    )


def parse_fixes(lines) -> tuple[list[GpsFix], Counter]:
    parser = NmeaParser()
    fixes = []
    for line in lines:
        try:
            fix = parser.feed(line)
        except NmeaRejected:
            continue
        if fix is not None:
            fixes.append(fix)
    return fixes, parser.rejected


def fix_xy(drive: SimulatedDrive, fix: GpsFix) -> tuple[float, float]:
    return drive.frame.to_xy(fix.lat_deg, fix.lon_deg)


def truth_xy(drive: SimulatedDrive, t_abs: float) -> tuple[float, float]:
    rel = t_abs - drive.config.start_time
    return float(drive.truth.at(rel, "x_m")), float(drive.truth.at(rel, "y_m"))


# -- files and determinism ---------------------------------------------------------------------


def _cli(tmp_path: Path, name: str, *extra: str) -> Path:
    prefix = tmp_path / name
    assert (
        main(
            [
                "simulate",
                "--out",
                str(prefix),
                "--profile",
                str(PROFILE_PATH),
                "--duration",
                "20",
                *extra,
            ]
        )
        == 0
    )
    return prefix


def _read(prefix: Path) -> dict[str, bytes]:
    return {
        ext: prefix.with_name(prefix.name + ext).read_bytes() for ext in (".log", ".nmea", ".json")
    }


def test_same_seed_same_bytes_other_seed_differs(tmp_path, capsys):
    prefix = _cli(tmp_path, "a", "--seed", "7", "--attack", "jump", "--attack-start", "10")
    first = _read(prefix)
    prefix = _cli(tmp_path, "a", "--seed", "7", "--attack", "jump", "--attack-start", "10")
    assert _read(prefix) == first
    other = _read(_cli(tmp_path, "a", "--seed", "8", "--attack", "jump", "--attack-start", "10"))
    assert other[".log"] != first[".log"] and other[".nmea"] != first[".nmea"]
    assert "wrote" in capsys.readouterr().out


def test_json_describes_the_drive(tmp_path):
    prefix = _cli(tmp_path, "j", "--attack", "drift", "--attack-start", "5", "--drift-mps", "2")
    meta = json.loads(prefix.with_name("j.json").read_text())
    assert meta["seed"] == 1 and meta["scenario"] == "urban" and meta["duration_s"] == 20
    assert meta["true_steering_ratio"] == 12.4 and meta["true_steering_offset_deg"] == 0.0
    assert meta["attack"]["kind"] == "drift"
    assert meta["attack"]["start_time"] == pytest.approx(START + 5.0)
    assert meta["attack"]["params"]["drift_mps"] == 2.0
    assert "--drift-mps 2.0" in meta["command"] and "--seed 1" in meta["command"]
    rows = meta["truth"]["rows"]
    assert len(rows) == 21 and rows[0][0] == START
    assert meta["can"]["frames"] == sum(1 for _ in prefix.with_name("j.log").open())


def test_reproduce_command_reproduces(tmp_path):
    prefix = _cli(
        tmp_path,
        "r",
        "--seed",
        "3",
        "--attack",
        "delay",
        "--attack-start",
        "8",
        "--delay-s",
        "4",
        "--gps-rate",
        "10",
        "--true-steering-offset-deg",
        "2.5",
    )
    first = _read(prefix)
    command = json.loads(first[".json"])["command"].split()
    assert command[:2] == ["canspoofd", "simulate"]
    assert main(command[1:]) == 0
    assert _read(prefix) == first


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert (
        main(
            [
                "simulate",
                "--out",
                str(tmp_path / "x"),
                "--profile",
                str(PROFILE_PATH),
                "--duration",
                "20",
                "--attack",
                "turn",
                "--attack-start",
                "19",
            ]
        )
        == 2
    )
    assert "no turn" in capsys.readouterr().err


# -- CAN -----------------------------------------------------------------------------------------


def test_frame_rates_and_log_format(profile, tmp_path):
    drive = run(profile, duration_s=20.0)
    path = tmp_path / "d.log"
    write_candump(path, drive.frames, drive.config.interface)
    records = list(read_candump(path))
    assert all(isinstance(r, FrameRecord) for r in records)
    assert path.read_text().startswith("(17672256")
    assert " vcan0 " in path.read_text().splitlines()[0]
    times = [r.time for r in records]
    assert times == sorted(times) and times[0] >= START and times[-1] < START + 20.0
    rates = {k: v / 20.0 for k, v in Counter(r.frame_id for r in records).items()}
    expected = {0x1F4: 50, 0x186: 100, 0x200: 50, 0x220: 25, 0x420: 5, 0x2F8: 20, 0x6A1: 1}
    assert set(rates) == set(expected)
    for frame_id, hz in expected.items():
        assert rates[frame_id] == pytest.approx(hz, rel=0.06, abs=0.1), hex(frame_id)
    assert 200 <= len(records) / 20.0 <= 300


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_speed_and_steering_decode_to_truth(profile, noise):
    drive = run(
        profile,
        duration_s=30.0,
        sensor_noise_scale=noise,
        speed_scale_error=0.02,
        true_steering_offset_deg=3.0,
        true_steering_ratio=14.0,
    )
    decoder = FrameDecoder(profile)
    # Half a DBC step (0.01 km/h, 0.1 deg) plus five sigma of the sensor noise.
    speed_tol = 0.005 / 3.6 + noise * 5 * 0.03 / 3.6 + 1e-9
    steer_tol = math.radians(0.05 + noise * 5 * 0.05) + 1e-9
    counters: dict[int, list[int]] = {0x1F4: [], 0x186: []}
    n = 0
    for frame in drive.frames:
        if frame.frame_id not in counters:
            continue
        rel = frame.time_us / 1e6 - START
        sample = decoder.decode(frame.frame_id, frame.data, frame.time_us / 1e6)
        counters[frame.frame_id].append(frame.data[7] & 0x0F)
        n += 1
        if isinstance(sample, SpeedSample):
            true = float(drive.truth.at(rel, "speed_mps")) * 1.02
            true = true if true >= SPEED_SENSOR_MIN_MPS else 0.0
            assert abs(sample.speed_mps - true) <= speed_tol
        else:
            true = float(drive.truth.at(rel, "steering_wheel_rad"))
            assert abs(sample.steering_wheel_rad - true) <= steer_tol
    assert n > 4000
    for seq in counters.values():
        assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(seq))
    # The true offset shows as the wheel reading on straight road.
    straight = np.abs(drive.truth.road_wheel_rad) < 1e-3
    assert np.degrees(np.median(drive.truth.steering_wheel_rad[straight])) == pytest.approx(
        3.0, abs=0.3
    )


def test_drive_is_realistic(profile):
    drive = run(profile, duration_s=60.0)
    truth = drive.truth
    speed = truth.speed_mps
    accel = np.diff(speed[::4]) / 0.02  # as a 50 Hz speed signal sees it
    assert accel.max() <= 2.01 and accel.min() >= -4.01
    assert 12.0 <= speed.max() <= 15.0
    turning = np.abs(truth.road_wheel_rad) > math.radians(10.0)
    assert turning.any() and speed[turning].max() < 7.0  # slow for corners
    rate = np.abs(np.diff(truth.steering_wheel_rad)) / 0.005
    assert rate.max() <= math.radians(400.0) + 1e-9
    highway = run(profile, duration_s=30.0, scenario="highway")
    assert 24.0 <= highway.truth.speed_mps.mean() <= 30.0


# -- NMEA ----------------------------------------------------------------------------------------


def test_nmea_parses_without_rejections(profile, tmp_path):
    drive = run(profile, duration_s=30.0, gps_rate_hz=5.0)
    fixes, rejected = parse_fixes(drive.gps.lines)
    assert not rejected
    assert len(fixes) == 150 and len(drive.gps.lines) == 300
    assert [f.time for f in fixes[:3]] == [START, START + 0.2, START + 0.4]
    # RMC comes before its GGA, so the first fix has no GGA data yet.
    assert all(
        8 <= f.satellites <= 12 and 0.8 <= f.hdop <= 1.2 and f.quality == 1 for f in fixes[1:]
    )
    errors = [math.dist(fix_xy(drive, f), truth_xy(drive, f.time)) for f in fixes]
    assert 0.3 < float(np.mean(errors)) < 4.0 and max(errors) < 8.0  # receiver noise, not more
    path = tmp_path / "d.nmea"
    path.write_text("\n".join(drive.gps.lines) + "\n")
    assert [r.time for r in read_nmea_file(path)][::2][:2] == [START, START + 0.2]


def test_dropout_sends_no_fix_sentences_only_in_the_window(profile):
    drive = run(profile, duration_s=30.0, attack=AttackSpec("dropout", start_s=10.0, dropout_s=8.0))
    fixes, rejected = parse_fixes(drive.gps.lines)
    assert rejected == Counter({"no_fix": 2 * 40})  # one RMC and one GGA per 5 Hz epoch
    times = [f.time - START for f in fixes]
    assert len(fixes) == 150 - 40
    assert not any(10.0 - 1e-6 <= t < 18.0 - 1e-6 for t in times)
    assert drive.attack is not None and drive.attack.end_s == pytest.approx(18.0)


# -- attack geometry (exact receiver, so the numbers are the attack's) ---------------------------


def exact(profile, attack: AttackSpec, **kwargs) -> tuple[SimulatedDrive, list[GpsFix]]:
    drive = run(profile, gps_noise_scale=0.0, attack=attack, **kwargs)
    fixes, rejected = parse_fixes(drive.gps.lines)
    assert not rejected
    return drive, fixes


def offsets(
    drive: SimulatedDrive, fixes: list[GpsFix], delay_s: float = 0.0
) -> list[tuple[float, float]]:
    return [
        (f.time - START, math.dist(fix_xy(drive, f), truth_xy(drive, f.time - delay_s)))
        for f in fixes
    ]


def test_jump_offsets_by_jump_m_to_the_left(profile):
    drive, fixes = exact(profile, AttackSpec("jump", start_s=12.0, jump_m=50.0))
    for t, d in offsets(drive, fixes):
        assert d == pytest.approx(50.0 if t >= 12.0 else 0.0, abs=0.05)
    heading = drive.attack.detail["heading_at_onset_rad"]
    fix = next(f for f in fixes if f.time - START >= 12.0)
    gx, gy = fix_xy(drive, fix)
    tx, ty = truth_xy(drive, fix.time)
    assert -math.sin(heading) * (gx - tx) + math.cos(heading) * (gy - ty) == pytest.approx(
        50.0, abs=0.05
    )


def test_drift_grows_at_drift_mps(profile):
    drive, fixes = exact(profile, AttackSpec("drift", start_s=10.0, drift_mps=2.0, duration_s=20.0))
    for t, d in offsets(drive, fixes):
        expected = 2.0 * (t - 10.0) if 10.0 <= t < 30.0 else 0.0
        assert d == pytest.approx(expected, abs=0.05)


def test_freeze_repeats_the_last_fix_with_speed_zero(profile):
    _, fixes = exact(profile, AttackSpec("freeze", start_s=15.0))
    before = [f for f in fixes if f.time - START < 15.0][-1]
    frozen = [f for f in fixes if f.time - START >= 15.0]
    assert len(frozen) == 125
    assert {(f.lat_deg, f.lon_deg) for f in frozen} == {(before.lat_deg, before.lon_deg)}
    assert all(f.speed_mps == 0.0 and f.course_deg == before.course_deg for f in frozen)
    assert before.speed_mps > 3.0  # the car was moving: the freeze is visible


def test_delay_reports_the_truth_delay_s_ago(profile):
    drive, fixes = exact(profile, AttackSpec("delay", start_s=12.0, delay_s=5.0))
    for _, d in offsets(drive, [f for f in fixes if f.time - START >= 12.0], delay_s=5.0):
        assert d < 0.05
    for _, d in offsets(drive, [f for f in fixes if f.time - START < 12.0]):
        assert d < 0.05
    late = [f for f in fixes if f.time - START >= 12.0]
    ve, vn = drive.truth.ground_velocity(np.array([f.time - START - 5.0 for f in late]))
    assert [f.speed_mps for f in late] == pytest.approx(np.hypot(ve, vn).tolist(), abs=0.01)


def test_push_reports_the_truth_delay_s_ahead(profile):
    drive, fixes = exact(profile, AttackSpec("push", start_s=12.0, delay_s=3.0))
    early = [f for f in fixes if f.time - START < 12.0]
    late = [f for f in fixes if 12.0 <= f.time - START < 40.0 - 3.0]
    assert all(d < 0.05 for _, d in offsets(drive, early))
    assert all(d < 0.05 for _, d in offsets(drive, late, delay_s=-3.0))
    assert (
        max(d for _, d in offsets(drive, late)) > 10.0
    )  # ahead of the car, by about 3 s of driving
    ve, vn = drive.truth.ground_velocity(np.array([f.time - START + 3.0 for f in late]))
    assert [f.speed_mps for f in late] == pytest.approx(np.hypot(ve, vn).tolist(), abs=0.01)
    assert drive.config.attack.params()["push_s"] == 3.0


def test_turn_mirrors_the_true_turn(profile):
    drive, fixes = exact(profile, AttackSpec("turn", start_s=5.0), duration_s=40.0)
    window = drive.attack
    assert window is not None and window.start_s >= 5.0
    before = [f for f in fixes if f.time - START < window.start_s]
    during = [f for f in fixes if f.time - START >= window.start_s]
    assert all(d < 0.05 for _, d in offsets(drive, before))
    # Over the turn and the straight after it: headings change by the same amount, other sign.
    t0, t1 = during[0].time, during[0].time + 12.0
    spoof_start = course_to_heading_rad(during[0].course_deg)
    spoof_end = course_to_heading_rad(next(f for f in during if f.time >= t1).course_deg)
    true_start = float(drive.truth.at(t0 - START, "heading_rad"))
    true_end = float(drive.truth.at(t1 - START, "heading_rad"))
    true_change, spoof_change = wrap_pi(true_end - true_start), wrap_pi(spoof_end - spoof_start)
    assert abs(true_change) > math.radians(80.0)
    assert spoof_change == pytest.approx(-true_change, abs=math.radians(2.0))
    # Same speed, and the two tracks part: tens of metres apart a few seconds after the turn.
    assert [f.speed_mps for f in during] == pytest.approx(
        [math.hypot(*drive.truth.ground_velocity(f.time - START)) for f in during], abs=0.01
    )
    assert max(d for _, d in offsets(drive, during)) > 30.0
    assert window.detail["true_turn"] == ("left" if true_change > 0 else "right")


def test_highway_turn_attack_uses_the_next_curve(profile):
    drive, fixes = exact(
        profile, AttackSpec("turn", start_s=5.0), duration_s=60.0, scenario="highway"
    )
    assert drive.attack is not None and drive.attack.start_s < 60.0
    assert max(d for _, d in offsets(drive, fixes)) > 1.0


def test_local_frame_origin_is_the_configured_start(profile):
    drive = run(profile, duration_s=10.0, origin_lat_deg=48.1, origin_lon_deg=11.5)
    frame = LocalFrame(48.1, 11.5)
    lat, lon = frame.to_latlon(float(drive.truth.x_m[0]), float(drive.truth.y_m[0]))
    assert (lat, lon) == pytest.approx((48.1, 11.5))
