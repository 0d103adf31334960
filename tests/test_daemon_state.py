"""The daemon's online calibration: what a run learns is saved, and the next run starts from it."""

from __future__ import annotations

import asyncio
import errno
import json
import shutil
import subprocess
import uuid
from dataclasses import replace

import pytest

from canspoofd.core.online_calibration import LearnedCalibration
from canspoofd.learn.state_file import MIN_LATENCY_SIGMA_S, save_state, state_path
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.events import Calibration
from canspoofd.model.profile import CALIBRATED_FIGURES
from canspoofd.offline.replay import replay
from conftest import FIXTURES
from test_daemon_live import Pty
from test_engine import straight_drive


def _daemon(profile, state_dir, **config) -> Daemon:
    config = {"iface": "vcan0", "gps": "/dev/null", **config}
    return Daemon(
        DaemonConfig(
            profile=profile, alert_socket=None, log_events=False, state_dir=state_dir, **config
        ),
        SdNotifier(None),
    )


def test_no_state_dir_no_learning(demo_profile):
    daemon = _daemon(demo_profile, None)
    assert daemon.learner is None and daemon.engine.learner is None


def test_a_saved_calibration_drives_the_next_run(demo_profile, tmp_path):
    save_state(LearnedCalibration(13.0, 1.0, 1.01, 500, 1.0), demo_profile, tmp_path)
    daemon = _daemon(demo_profile, tmp_path)
    assert daemon.engine.profile.steering_ratio == pytest.approx(13.0)
    assert daemon.engine.profile.steering_offset_deg == pytest.approx(1.0)
    assert daemon.engine.profile.speed_scale == pytest.approx(1.01)
    # Another car's file is ignored: the configured profile stands.
    other = replace(demo_profile, name="another car")
    assert _daemon(other, tmp_path).engine.profile.steering_ratio == other.steering_ratio


def test_what_a_run_learns_is_saved_only_when_it_grew(demo_profile, tmp_path):
    daemon = _daemon(demo_profile, tmp_path)
    daemon.save_learned()
    assert not state_path(tmp_path).exists()  # nothing learned yet, nothing written
    for t, kind, payload in straight_drive(demo_profile, seconds=30.0):
        if kind == 0:
            daemon.engine.feed_frame(payload[0], payload[1], t)
        else:
            daemon.engine.feed_sentence(payload)
    daemon.save_learned()
    body = json.loads(state_path(tmp_path).read_text())
    assert body["spans_used"] > 50 and body["vehicle"]["name"] == demo_profile.name
    before = state_path(tmp_path).stat().st_mtime_ns
    daemon.save_learned()  # nothing new: no rewrite
    assert state_path(tmp_path).stat().st_mtime_ns == before


def test_an_unwritable_state_dir_is_logged_not_fatal(demo_profile, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    daemon = _daemon(demo_profile, blocker / "state")
    for t, kind, payload in straight_drive(demo_profile, seconds=20.0):
        if kind == 0:
            daemon.engine.feed_frame(payload[0], payload[1], t)
        else:
            daemon.engine.feed_sentence(payload)
    daemon.save_learned()  # must not raise


@pytest.mark.parametrize(
    "ratio, status", [("1e9", "state_out_of_bounds"), ("9" * 400, "state_corrupt")]
)
def test_a_hostile_state_file_is_refused_counted_and_not_saved_back(
    demo_profile, tmp_path, ratio, status
):
    """A ratio no learning could reach: the configured car stands, the summary says why, the file
    stays."""
    vehicle = json.dumps({"name": demo_profile.name, "dbc_path": str(demo_profile.dbc_path)})
    text = (
        f'{{"schema": 1, "vehicle": {vehicle}, "steering_ratio": {ratio}, '
        '"steering_offset_deg": 0, "speed_scale": 1, "spans_used": 5}'
    )
    state_path(tmp_path).write_text(text)
    # Neither stops the daemon (an exit 1 that systemd would restart forever).
    daemon = _daemon(demo_profile, tmp_path)
    assert daemon.engine.profile.steering_ratio == demo_profile.steering_ratio
    assert daemon.summary().counts[status] == 1
    daemon.save_learned()  # nothing learned this run: the refused file is not rewritten either
    assert state_path(tmp_path).read_text() == text


@pytest.fixture
def tiny_tmpfs(tmp_path):
    """A 16 KiB tmpfs: a disk that really fills up (mount rights: root or a user namespace)."""
    mountpoint = tmp_path / "tiny"
    mountpoint.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount(8) here to make a small tmpfs")
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(mountpoint)],
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        pytest.skip(
            f"cannot mount a small tmpfs here: {result.stderr.strip() or result.returncode}"
        )
    try:
        yield mountpoint
    finally:
        subprocess.run(["umount", str(mountpoint)], check=True)


def _fill(directory) -> None:
    with open(directory / "filler", "wb", buffering=0) as out:
        try:
            while True:
                out.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


def test_a_full_state_disk_is_counted_logged_sparingly_and_retried(
    demo_profile, tiny_tmpfs, capsys
):
    daemon = _daemon(demo_profile, tiny_tmpfs)
    for t, kind, payload in straight_drive(demo_profile, seconds=20.0):
        if kind == 0:
            daemon.engine.feed_frame(payload[0], payload[1], t)
        else:
            daemon.engine.feed_sentence(payload)
    _fill(tiny_tmpfs)
    capsys.readouterr()
    for _ in range(12):
        daemon.save_learned()  # must not raise; each period tries again
    assert daemon.summary().counts["calibration_save_failed"] == 12
    logged = capsys.readouterr()
    assert (logged.out + logged.err).count(
        "calibration_save_failed"
    ) == 4  # the 1st, 2nd, 3rd and 10th
    assert sorted(p.name for p in tiny_tmpfs.iterdir()) == [
        "filler"
    ]  # no temporary file left behind
    (tiny_tmpfs / "filler").unlink()  # space again: the next period saves
    daemon.save_learned()
    assert state_path(tiny_tmpfs).exists()
    assert "calibration_save_resumed" in "".join(capsys.readouterr())


# -- a restart starts from what was learned well -------------------------------------------------


def _drive(daemon: Daemon, name: str) -> list[Calibration]:
    """The fixture drive through the daemon's engine, then the save run() makes at stop; the
    estimator's calibration events."""
    events = list(replay(daemon.engine, FIXTURES / f"{name}.log", FIXTURES / f"{name}.nmea"))
    daemon.save_learned()
    return [e for e in events if isinstance(e, Calibration) and e.source == "estimator"]


@pytest.fixture
def spec_profile(demo_profile):
    """The demo car as a spec sheet gives it: calibrated for nothing."""
    return replace(demo_profile, calibrated=frozenset())


def test_the_next_run_starts_from_what_the_first_learned_well(spec_profile, tmp_path):
    """clean_urban (150 s, eight corners) on the spec-sheet car: the estimator's four figures
    converge and the online learner's are valid; the restart is calibrated for all three, starts
    at the estimator's figures and its latency, and its estimator starts from the calibrated
    priors where the first run's started from the spec sheet's."""
    first = _daemon(spec_profile, tmp_path)
    assert first.engine.profile.calibrated == frozenset()
    first_events = _drive(first, "clean_urban")
    body = json.loads(state_path(tmp_path).read_text())
    assert body["steering_valid"] is True and body["scale_valid"] is True
    saved = body["estimator"]
    assert set(saved) == {"steering_ratio", "steering_offset_deg", "speed_scale", "gps_latency_s"}
    assert saved["steering_ratio"]["value"] == pytest.approx(12.4, rel=0.05)  # the true ratio

    second = _daemon(spec_profile, tmp_path)
    profile = second.engine.profile
    assert profile.calibrated == frozenset(CALIBRATED_FIGURES)
    assert profile.steering_ratio == saved["steering_ratio"]["value"]
    assert profile.speed_scale == saved["speed_scale"]["value"]
    assert profile.estimator.gps_latency_s == saved["gps_latency_s"]["value"]
    assert profile.estimator.gps_latency_sigma_s == max(
        saved["gps_latency_s"]["sigma"], MIN_LATENCY_SIGMA_S
    )
    second_events = _drive(second, "clean_urban")
    # Each run's first calibration event: the first run starts from the spec sheet's priors, the
    # second from the calibrated ones and the learned latency's sigma.
    first_sigma, second_sigma = (
        {name: figure.sigma for name, figure in events[0].figures.items()}
        for events in (first_events, second_events)
    )
    # (a few fixes in: a sigma is at most where its prior started).
    cfg = spec_profile.estimator
    tight = {
        "steering_ratio": spec_profile.steering_ratio * cfg.gain_sigma,
        "steering_offset_deg": cfg.offset_sigma_deg,
        "speed_scale": cfg.speed_scale_sigma,
        "gps_latency_s": profile.estimator.gps_latency_sigma_s,
    }
    for name, sigma in tight.items():
        assert second_sigma[name] <= 1.01 * sigma < first_sigma[name] / 1.3, name
    assert first_events[0].converged == ()
    # The second run saved again, and the third starts where the second ended: still calibrated.
    assert _daemon(spec_profile, tmp_path).engine.profile.calibrated == frozenset(
        CALIBRATED_FIGURES
    )


def test_a_run_without_the_estimator_or_turns_keeps_what_the_file_learned(spec_profile, tmp_path):
    """The paper's detector on clean_highway: no estimator figures and no steering learned in
    this run; the save keeps the file's estimator section and its steering as valid."""
    _drive(_daemon(spec_profile, tmp_path), "clean_urban")
    before = json.loads(state_path(tmp_path).read_text())
    highway = _daemon(spec_profile, tmp_path, detector="paper")
    _drive(highway, "clean_highway")
    assert not highway.learner.steering_valid
    after = json.loads(state_path(tmp_path).read_text())
    assert after["spans_used"] > before["spans_used"]  # it did save
    assert after["estimator"] == before["estimator"]
    assert after["steering_valid"] is True
    assert _daemon(spec_profile, tmp_path).engine.profile.calibrated == frozenset(
        CALIBRATED_FIGURES
    )


def test_a_run_that_learns_nothing_leaves_the_file_as_it_was(spec_profile, tmp_path):
    """The whole daemon on a virtual bus and a pty, stopped at once: the save at stop has nothing
    new, and the file (its estimator section, its valid flags) is not rewritten."""
    _drive(_daemon(spec_profile, tmp_path), "clean_urban")
    text = state_path(tmp_path).read_text()
    pty = Pty()
    daemon = _daemon(
        spec_profile,
        tmp_path,
        iface=f"state-{uuid.uuid4().hex[:8]}",
        gps=pty.name,
        can_interface="virtual",
    )
    assert daemon.engine.profile.calibrated == frozenset(CALIBRATED_FIGURES)
    stop = asyncio.Event()
    stop.set()
    try:
        summary = asyncio.run(asyncio.wait_for(daemon.serve(stop), 20))
    finally:
        pty.close()
    assert summary.counts["state_loaded"] == 1
    assert state_path(tmp_path).read_text() == text
