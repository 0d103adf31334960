"""The live daemon as a process on a kernel vcan0: detection, link and GPS faults, SIGTERM, load.

`python -m canspoofd --iface vcan0 --gps $TMPDIR/.../gps --alert-socket $TMPDIR/.../alerts.sock`
runs as a separate process with NOTIFY_SOCKET pointing at a datagram socket the test reads.
Recorded drives from vcan_fixtures/ are played onto vcan0 by canplayer at their recorded pace,
and their NMEA is written into a pty (behind a symlink) on the same clock; see daemon_harness.py.

Only inside tests/vcan/run (skipped otherwise, like test_vcan_smoke.py). In the TCG VM real time is
real time, so the drives are windows of the fixtures: an attack from 25 s before its onset (the
engine is warmed up after ~9 s; offline `canspoofd replay` of these windows detects at exactly the
same log times as of the whole drives), and 70 s of the clean urban drive with the faults in it.

Detection bounds are in log time: the replay delay in the golden files (tests/golden/)
plus PACING_TOLERANCE_S for pacing and receive-stamp jitter. Event times are receive times (wall
clock) and are mapped back to log time through the playback's start.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import time

import pytest
from daemon_harness import (
    IFACE,
    REPO,
    can_stats,
    decoded_ids,
    figure,
    frame_id,
    ip,
    link_stats,
    load_drive,
    wait_for,
)

IN_TIER = bool(os.environ.get("CANSPOOFD_VCAN_TIER"))
pytestmark = pytest.mark.skipif(not IN_TIER, reason="vcan tier only: run via tests/vcan/run")

PACING_TOLERANCE_S = 3.0
WARMUP_S = 25.0  # how much of a drive is played before an attack's onset
WATCHDOG_USEC = 10_000_000


def assert_clean_stop(daemon, stopped) -> None:
    """SIGTERM ends the daemon cleanly: status 0, STOPPING=1 to the manager, a summary event."""
    assert stopped.returncode == 0, (
        f"exit status {stopped.returncode}; stderr: {daemon.stderr_tail()!r}"
    )
    assert daemon.notify.seen("STOPPING=1"), daemon.notify.messages[-5:]
    assert stopped.summary.get("event") == "summary", "no summary event on the alert socket"
    assert daemon.logs("summary"), "no summary event in the daemon's log"
    assert (
        daemon.logs("signal_received") and daemon.logs("signal_received")[0]["signal"] == "SIGTERM"
    )


# -- detection ------------------------------------------------------------------------------------


def replay_delay_s(name: str, method: str, detector: str, onset: float) -> float:
    """Onset to alarm in offline replay: the golden file the host tier checks (tests/golden/)."""
    stem = f"{name}.{method}" if detector == "paper" else f"{name}.{method}.{detector}"
    golden = REPO / "tests" / "golden" / f"{stem}.jsonl"
    alarms = [json.loads(line) for line in golden.read_text().splitlines()]
    return next(a["time"] for a in alarms if a["event"] == "spoofing_detected") - onset


@pytest.mark.parametrize(
    "name, method, detector",
    [
        (
            "attack_turn",
            "kinematic",
            "paper",
        ),  # the paper's attack under its rule (10 fixes > 15 m)
        ("attack_jump", "regression", "paper"),  # a 50 m jump, Method II (1 fix > 15 m)
        (
            "attack_turn",
            "kinematic",
            "consistency",
        ),  # the paper's attack, the default detector (course test)
    ],
)
def test_attack_detected_live(vcan_link, daemon, playback, name, method, detector):
    t_test = time.monotonic()
    full = load_drive(name)
    onset = full.onset
    replay_delay = replay_delay_s(name, method, detector, onset)
    bound = replay_delay + PACING_TOLERANCE_S
    drive = full.window(onset - full.start - WARMUP_S, onset - full.start + bound + 2.0)

    d = daemon("--method", method, "--detector", detector)
    pb = playback(drive)
    pb.start()
    # Wait until (log) onset + bound, plus what a TCG guest may need to hand the event on.
    deadline = pb.wall(onset + bound) + 5.0
    wait_for(
        lambda: d.alerts.events("spoofing_detected"),
        max(1.0, deadline - time.time()),
        f"spoofing_detected within {bound:.1f} s of the {name} onset",
        alive=d.check_alive,
    )
    first = d.alerts.events("spoofing_detected")[0]
    delay = pb.log_time(first["time"]) - onset
    pb.stop()
    stopped = d.stop()

    figure(
        f"{name} ({method}, {detector}): detected {delay:+.2f} s after onset "
        f"(log time; replay {replay_delay:+.1f} s, bound {bound:.1f} s), "
        f"distance {first['distance_m']:.1f} m; daemon ready in {d.ready_s:.1f} s, "
        f"stop {stopped.stop_s:.1f} s, canplayer sync latency {pb.latency_s * 1e3:.0f} ms, "
        f"test {time.monotonic() - t_test:.0f} s"
    )
    assert -0.1 <= delay <= bound, f"detected {delay:+.2f} s after onset, bound {bound:.1f} s"
    assert len(d.alerts.events("spoofing_detected")) == 1
    assert first["method"] == method and first["detector"] == detector
    assert_clean_stop(d, stopped)
    assert stopped.counts.get("spoofing_detected") == 1
    assert stopped.counts["bad_inputs"] == 0, {
        k: v for k, v in stopped.counts.items() if v and k.startswith(("can_", "nmea_", "gps_"))
    }


# -- a clean drive with the link and the GPS port failing under it --------------------------------


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_clean_drive_survives_link_and_gps_faults(vcan_link, daemon, playback, detector):
    """clean_urban 10-80 s: link down 3 s, link deleted 3 s and re-added, GPS pty swapped; no alarm.

    Method II. Under the paper's rule its one-fix rule is the stricter test of outages: fixes more
    than max_can_gap_s after the last frame go untested, and after can_timeout_s the track is
    re-anchored. Under consistency the estimator restarts after can_timeout_s and keeps what it
    learned; here the played CAN lags the NMEA by a few hundred ms (TCG), which the filter's latency
    state takes up (without it, this drive false-alarms on the speed test after each outage).
    """
    t_test = time.monotonic()
    full = load_drive("clean_urban")
    drive = full.window(10.0, 80.0)
    S = full.start
    down, up = S + 25.0, S + 28.0  # ip link set down / up
    gone, back = S + 40.0, S + 43.0  # ip link del / add + up
    swap = S + 55.0  # GPS unplugged and plugged in again

    d = daemon("--method", "regression", "--detector", detector, watchdog_usec=WATCHDOG_USEC)
    pb = playback(drive)
    pb.start(until=down)

    def last_frames() -> int:
        status = d.notify.last_status()
        return status.frames if status else 0

    # 1. link down, up: the bus fails with ENETDOWN, is re-created, frames flow again
    pb.wait_can(timeout=max(30.0, pb.wall(down) - time.time() + 30.0))
    pb.sleep_until(down)
    ip("link", "set", IFACE, "down")
    can_down = d.wait_log("can_down", 1)
    pb.sleep_until(up)
    ip("link", "set", IFACE, "up")
    pb.play_can(up, gone)
    can_up = d.wait_log("can_up", 1)
    frames_at_up = last_frames()
    d.wait_status(
        lambda s: s.wall > can_up["_wall"] and s.frames > frames_at_up and s.can == "up",
        30,
        "STATUS= frames increasing after link up",
    )

    # 2. link deleted, re-added: ENODEV, then a new bus on the new interface
    pb.wait_can(timeout=max(30.0, pb.wall(gone) - time.time() + 30.0))
    pb.sleep_until(gone)
    ip("link", "del", IFACE)
    can_gone = d.wait_log("can_down", 2)
    pb.sleep_until(back)
    ip("link", "add", "dev", IFACE, "type", "vcan")
    ip("link", "set", IFACE, "up")
    pb.play_can(back)
    can_back = d.wait_log("can_up", 2)
    frames_at_back = last_frames()
    d.wait_status(
        lambda s: s.wall > can_back["_wall"] and s.frames > frames_at_back and s.can == "up",
        30,
        "STATUS= frames increasing after the link was re-added",
    )

    # 3. the GPS pty closes and a new one appears at the same path
    pb.sleep_until(swap)
    status = d.notify.last_status()
    fixes_before = status.fixes if status else 0
    d.gps.swap()
    d.wait_log("gps_down", 1)
    gps_up = d.wait_log("gps_up", 1)
    d.wait_status(
        lambda s: s.wall > gps_up["_wall"] and s.fixes > fixes_before and s.gps_port == "up",
        30,
        "STATUS= fixes increasing after the GPS port came back",
    )

    pb.wait_done(timeout=pb.wall(drive.frame_times[-1]) - time.time() + 30.0)
    stopped = d.stop()
    c = stopped.counts

    ids = decoded_ids()
    sent_speed = pb.sent[ids["speed"]]
    sent_decoded = sent_speed + pb.sent[ids["steering"]]
    epochs = len(set(drive.sentence_times))
    figure(
        f"clean_urban 10-80 s with faults ({detector}): "
        f"can_down errno {can_down.get('errno')} (down) / {can_gone.get('errno')} (del); "
        f"can_up after {can_up.get('down_s')} s / {can_back.get('down_s')} s; "
        f"gps_up after {gps_up.get('down_s')} s"
    )
    figure(
        f"  summary: frames {c.get('frames')} of {sent_decoded} decoded-ID frames sent, "
        f"speed_samples {c.get('speed_samples')} of {sent_speed}, "
        f"fixes {c.get('fixes')} of {epochs} epochs "
        f"({pb.epochs_failed} writes failed), can_outages {c.get('can_outages', 0)}, "
        f"fixes_without_can {c.get('fixes_without_can', 0)}, "
        f"fixes_untested {c.get('fixes_untested', 0)}, "
        f"can_failures {c.get('can_failures')}, can_reconnects {c.get('can_reconnects')}, "
        f"gps_failures {c.get('gps_failures')}, gps_reconnects {c.get('gps_reconnects')}, "
        f"max error {stopped.summary.get('reconstruction_error_m', {}).get('max') or 0:.1f} m; "
        f"test {time.monotonic() - t_test:.0f} s"
    )

    # the point: faults are not spoofing (the engine re-anchors and leaves fixes untested meanwhile)
    alarms = [
        (round(pb.log_time(a["time"]) - S, 2), a.get("test"), a.get("statistic"), a.get("gate"))
        for a in d.alerts.events("spoofing_detected")
    ]
    assert not alarms, f"(seconds into the drive, test, statistic, gate): {alarms}"
    assert c.get("spoofing_detected", 0) == 0
    assert_clean_stop(d, stopped)
    assert can_down.get("errno") == errno.ENETDOWN
    assert can_gone.get("errno") in (errno.ENODEV, errno.ENETDOWN)
    assert c["can_failures"] == 2 and c["can_reconnects"] == 2
    assert c["gps_failures"] == 1 and c["gps_reconnects"] == 1
    assert c.get("can_outages", 0) == 2  # both gaps are 3 s > can_timeout_s 2 s: re-anchored twice
    assert c["bad_inputs"] == 0
    # Decoding resumed after each fault: at most ~1.5 s of speed frames lost per re-open (50 Hz).
    assert c["speed_samples"] >= sent_speed - 2 * 75, (c["speed_samples"], sent_speed)
    # Fixes kept coming: at most 2 s of epochs lost around the GPS re-plug.
    assert c["fixes"] >= epochs - 10, (c["fixes"], epochs)
    assert d.notify.seen("WATCHDOG=1")
    assert not d.logs("watchdog_starved")


# -- throughput -----------------------------------------------------------------------------------


def test_throughput_canplayer_flood(vcan_link, daemon, workdir):
    """A whole drive as fast as canplayer can push it (-t): the daemon survives and decodes it.

    Sent = the log's lines for the decoded IDs (the daemon's kernel filters pass only those).
    Offered = the kernel's matched-frames counter (RXMF; the daemon's socket is the only receiver).
    A raw socket's receive-queue overflow is counted only in the socket itself, invisible from
    outside, so drops are inferred as offered - received. No speed is asserted (TCG).
    """
    t_test = time.monotonic()
    drive = load_drive("clean_highway")
    log = drive.write_log(workdir / "flood.log")
    total = len(drive.frame_lines)
    wanted = set(decoded_ids().values())
    sent_decoded = sum(1 for line in drive.frame_lines if frame_id(line) in wanted)

    d = daemon()
    before_can, before_link = can_stats(), link_stats()
    t = time.monotonic()
    player = subprocess.run(
        ["canplayer", "-t", "-I", str(log), f"{IFACE}=vcan0"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    push_s = time.monotonic() - t
    assert player.returncode == 0, player.stderr

    # Wait for the daemon to drain its socket: two STATUS= (5 s apart) with the same frame count.
    t_after = time.time()

    def settled() -> bool:
        s = [x for x in d.notify.statuses() if x.wall >= t_after]
        return len(s) >= 2 and s[-1].frames == s[-2].frames > 0

    wait_for(
        settled,
        60,
        "the daemon's frame count to settle after the flood",
        alive=d.check_alive,
        poll=0.5,
    )
    after_can, after_link = can_stats(), link_stats()
    stopped = d.stop()
    c = stopped.counts

    offered = after_can["RXMF"] - before_can["RXMF"]
    txf = after_can["TXF"] - before_can["TXF"]
    backlog_drops = after_link["rx"]["dropped"] - before_link["rx"]["dropped"]
    received = c.get("frames", 0)
    figure(
        f"throughput (canplayer -t, clean_highway): {total} frames sent in {push_s:.2f} s "
        f"({total / push_s:,.0f} frames/s, kernel TXF {txf}); decoded IDs: {sent_decoded} sent, "
        f"{offered} offered to the daemon's socket (RXMF), {received} received "
        f"(speed {c.get('speed_samples')}, steering {c.get('steering_samples')}) = "
        f"{100 * received / max(sent_decoded, 1):.1f} %; "
        f"inferred socket-queue drops {offered - received}, "
        f"vcan0 rx dropped {backlog_drops}; test {time.monotonic() - t_test:.0f} s"
    )

    assert_clean_stop(d, stopped)
    assert txf == total, (txf, total)  # canplayer put every line on the bus
    assert received > 0
    assert received <= offered <= sent_decoded
    if backlog_drops == 0:
        assert offered == sent_decoded  # the kernel handed every decoded-ID frame to the filter
    assert (
        c.get("speed_samples", 0) + c.get("steering_samples", 0) == received
    )  # every frame it got decoded
    assert c["bad_inputs"] == 0
