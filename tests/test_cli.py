"""The command line as a user runs it: subprocesses, exit codes, one-line errors, files written."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import FIXTURES, PROFILES, REPO


def canspoofd(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "canspoofd", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        **kw,
    )


def test_replay_writes_json_lines_events(tmp_path):
    out = tmp_path / "events.jsonl"
    done = canspoofd(
        "replay",
        "--can",
        str(FIXTURES / "attack_jump.log"),
        "--gps",
        str(FIXTURES / "attack_jump.nmea"),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--events",
        str(out),
        "--positions",
        "--quiet",
    )
    assert done.returncode == 0, done.stderr
    events = [json.loads(line) for line in out.read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds[0] == "started" and kinds[-1] == "summary" and "spoofing_detected" in kinds
    alarm = next(e for e in events if e["event"] == "spoofing_detected")
    assert set(alarm) >= {"time", "gps", "reconstructed", "distance_m", "method", "detector"}
    assert set(alarm["gps"]) == {"lat", "lon"}
    sources = {e["source"] for e in events if e["event"] == "position"}
    assert sources == {"gps", "reconstructed"}


def test_replay_to_stdout_is_deterministic():
    args = (
        "replay",
        "--can",
        str(FIXTURES / "attack_turn.log"),
        "--gps",
        str(FIXTURES / "attack_turn.nmea"),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--method",
        "regression",
        "--quiet",
    )
    first, second = canspoofd(*args), canspoofd(*args)
    assert first.returncode == 0 and first.stdout == second.stdout and first.stdout.count("\n") >= 3


def test_demo_prints_alerts_and_writes_a_png(tmp_path):
    png = tmp_path / "demo.png"
    done = canspoofd("demo", "--out", str(png))
    assert done.returncode == 0, done.stderr
    assert "SPOOFING DETECTED" in done.stdout and "summary:" in done.stdout
    assert "detected" in done.stdout.splitlines()[-2]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


@pytest.mark.parametrize(
    "args,message",
    [
        (
            ("replay", "--can", "nope.log", "--gps", "nope.nmea", "--profile", "dbc/demo.toml"),
            "does not exist",
        ),
        (
            ("replay", "--can", "x.log", "--gps", "x.nmea", "--profile", "nope.toml"),
            "profile nope.toml does not exist",
        ),
        (("demo", "--fixture", "no_such_drive"), "no fixture 'no_such_drive'"),
    ],
)
def test_errors_are_one_line_with_nonzero_status(args, message):
    done = canspoofd(*args)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("canspoofd: error:") and message in lines[0]


def test_calibrate_refuses_a_short_drive(tmp_path):
    short = tmp_path / "short.nmea"
    short.write_text(
        "".join(
            line + "\n" for line in (FIXTURES / "clean_urban.nmea").read_text().splitlines()[:200]
        )
    )
    done = canspoofd(
        "calibrate",
        "--can",
        str(FIXTURES / "clean_urban.log"),
        "--gps",
        str(short),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--out",
        str(tmp_path / "p.toml"),
    )
    assert done.returncode == 2 and "drive too short" in done.stderr


def test_noise_only_calibration_refuses_a_short_drive(tmp_path):
    short = tmp_path / "short.nmea"
    short.write_text(
        "".join(
            line + "\n" for line in (FIXTURES / "clean_urban.nmea").read_text().splitlines()[:200]
        )
    )
    done = canspoofd(
        "calibrate",
        "--noise-only",
        "--can",
        str(FIXTURES / "clean_urban.log"),
        "--gps",
        str(short),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--out",
        str(tmp_path / "p.toml"),
    )
    assert done.returncode == 2 and "estimating the noise needs at least 30" in done.stderr
    assert not (tmp_path / "p.toml").exists()


def test_calibrate_writes_a_profile_that_loads(tmp_path):
    out = tmp_path / "sub" / "calibrated.toml"
    done = canspoofd(
        "calibrate",
        "--can",
        str(FIXTURES / "clean_urban.log"),
        "--gps",
        str(FIXTURES / "clean_urban.nmea"),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    assert "steering ratio" in done.stdout and f"wrote {out}" in done.stdout
    assert (
        "noise figures" in done.stdout
        and "mean NIS" in done.stdout
        and "replays of the drive" not in done.stderr  # a progress bar only on a terminal
    )
    from canspoofd.model.profile import load_profile

    profile = load_profile(out)
    assert profile.dbc_path == (REPO / "dbc" / "canspoofd_demo.dbc").resolve()
    assert 11.0 <= profile.steering_ratio <= 14.0 and len(profile.regression_coeffs) == 4
    assert "calibrated = true" in out.read_text() and "(calibrated = true)" in done.stdout


def _spec_sheet(tmp_path, steering_ratio=12.4):
    """The demo car's profile as its owner would write it: uncalibrated, and with the ratio a
    spec sheet gives (the car's is 12.4)."""
    spec_sheet = tmp_path / "spec.toml"
    spec_sheet.write_text(
        (PROFILES / "demo.toml")
        .read_text()
        .replace("calibrated = true", "calibrated = false")
        .replace("steering_ratio = 12.4", f"steering_ratio = {steering_ratio}")
        .replace('dbc = "canspoofd_demo.dbc"', f'dbc = "{PROFILES / "canspoofd_demo.dbc"}"')
    )
    return spec_sheet


@pytest.mark.parametrize("noise", [pytest.param(True, marks=pytest.mark.slow), False])
def test_commission_writes_what_the_daemon_would_start_from(tmp_path, noise):
    """An urban drive commissions the spec sheet: what was learned well is calibrated, and the
    noise figures are estimated on that profile, its calibrated priors in."""
    out = tmp_path / "car.toml"
    done = canspoofd(
        "commission",
        *([] if noise else ["--no-noise"]),
        "--can",
        str(FIXTURES / "clean_urban.log"),
        "--gps",
        str(FIXTURES / "clean_urban.nmea"),
        "--profile",
        str(_spec_sheet(tmp_path, steering_ratio=14.0)),  # 13 % off, as spec sheets are
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    assert f"wrote {out}" in done.stdout and "receiver latency" in done.stdout
    assert ("mean NIS" in done.stdout) is noise
    from canspoofd.learn.noise_estimation import FIGURES
    from canspoofd.model.profile import load_profile

    profile = load_profile(out)
    assert profile.calibrated  # 150 s of town teach the demo car's figures well
    assert profile.steering_ratio == pytest.approx(12.4, rel=0.05)
    if noise:
        said = {line.split()[0]: line for line in done.stdout.splitlines() if line.startswith("  ")}
        for name in FIGURES:
            assert f"{getattr(profile.estimator, name):g}" in said[name]


def test_calibrate_on_a_straight_highway_says_what_it_calibrated(tmp_path):
    spec_sheet = _spec_sheet(tmp_path)
    out = tmp_path / "highway.toml"
    done = canspoofd(
        "calibrate",
        "--no-noise",
        "--can",
        str(FIXTURES / "clean_highway.log"),
        "--gps",
        str(FIXTURES / "clean_highway.nmea"),
        "--profile",
        str(spec_sheet),
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    said = [line for line in done.stdout.splitlines() if line.startswith("calibrated ")]
    assert len(said) == 1
    assert "steering offset, speed scale; not steering ratio (drive too straight" in said[0]
    assert "online learner" in said[0] and "noise figures" not in done.stdout
    from canspoofd.model.profile import load_profile

    profile = load_profile(out)
    assert profile.calibrated == {"steering_offset_deg", "speed_scale"}
    assert profile.steering_ratio == 12.4 and profile.regression_coeffs == ()


def without_matplotlib(*args: str, cwd) -> subprocess.CompletedProcess:
    """canspoofd in a Python where ``import matplotlib`` fails (as without the plot extra);
    stderr merged into stdout, unbuffered, so the order of the lines is the order they were
    written."""
    code = (
        "import sys; sys.modules['matplotlib'] = None; from canspoofd.cli import main; "
        "sys.exit(main(sys.argv[1:]))"
    )
    return subprocess.run(
        [sys.executable, "-u", "-c", code, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_demo_without_matplotlib_warns_first_then_prints_the_alerts(tmp_path):
    png = tmp_path / "demo.png"
    done = without_matplotlib("demo", "--out", str(png), cwd=tmp_path)
    assert done.returncode == 0, done.stdout
    lines = done.stdout.splitlines()
    warning = next(i for i, line in enumerate(lines) if "matplotlib is not installed" in line)
    first_alert = next(i for i, line in enumerate(lines) if "SPOOFING DETECTED" in line)
    assert warning < first_alert  # checked before the replay, not after it
    assert "pip install 'canspoofd[plot]'" in lines[warning]
    assert "after the attack began" in done.stdout and not png.exists()


def test_evaluate_with_plots_without_matplotlib_warns_and_scores(tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    for suffix in (".log", ".nmea", ".json"):
        (one / f"attack_jump{suffix}").write_bytes((FIXTURES / f"attack_jump{suffix}").read_bytes())
    (tmp_path / "dbc").symlink_to(PROFILES)  # the fixture names dbc/demo.toml beside its folder
    done = without_matplotlib("evaluate", "--fixtures-dir", "one", "--out", "res", cwd=tmp_path)
    assert done.returncode == 0, done.stdout
    assert "matplotlib is not installed, so no plots" in done.stdout
    assert done.stdout.count("| attack_jump |") == 4 and not (tmp_path / "res" / "plots").exists()


def test_evaluate_of_nothing_is_an_error_that_says_what_to_pass(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    done = canspoofd(
        "evaluate", "--no-plots", "--fixtures-dir", str(empty), "--out", str(tmp_path / "out")
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("canspoofd: error: nothing to evaluate")
    assert "--fixtures-dir DIR" in lines[0] and "--real-data DIR" in lines[0]
    assert not (tmp_path / "out").exists()


def test_evaluate_refuses_a_real_data_folder_that_does_not_exist(tmp_path):
    done = canspoofd("evaluate", "--no-plots", "--real-data", str(tmp_path / "nope"))
    assert done.returncode == 2
    assert f"real-data folder {tmp_path / 'nope'} (from --real-data) does not exist" in done.stderr


def test_simulate_and_encode_openxc_default_to_the_bundled_profiles(tmp_path):
    from canspoofd.data import profile_path

    done = subprocess.run(
        [sys.executable, "-m", "canspoofd", "simulate", "--out", "d", "--duration", "15"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    meta = json.loads((tmp_path / "d.json").read_text())
    assert meta["profile"] == str(profile_path("demo.toml"))
    assert f"--profile {profile_path('demo.toml')}" in meta["command"]
    trace = tmp_path / "t.trace"
    trace.write_text(
        '1400000000.0: {"name": "vehicle_speed", "value": 36.0}\n'
        '1400000000.1: {"name": "steering_wheel_angle", "value": 2.0}\n'
    )
    done = canspoofd("encode-openxc", str(trace), "--out", str(tmp_path / "e"))
    assert done.returncode == 0, done.stderr
    assert "1 speed + 1 steering frames" in done.stdout
