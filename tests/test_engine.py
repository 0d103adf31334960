"""The core end to end on a programmatic drive: frames and sentences in, events out."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from canspoofd.core.decode import FrameDecoder, encode_speed_and_steering, load_dbc
from canspoofd.core.engine import CLOCK_STEP_SAMPLES, Engine
from canspoofd.core.estimator.pipeline import EstimatorPipeline
from canspoofd.core.nmea import format_fix
from canspoofd.model.events import (
    GpsLost,
    GpsRestored,
    IntegrityState,
    Position,
    SpoofingCleared,
    SpoofingDetected,
    Started,
    Summary,
)
from canspoofd.model.geo import LocalFrame
from canspoofd.model.samples import GpsFix
from conftest import FIXTURES

T0 = 1767225600.0
LAT0, LON0 = 42.30, -83.23
SPEED_MPS = 10.0


def straight_drive(
    profile,
    *,
    seconds=60.0,
    jump_at=None,
    jump_m=50.0,
    second_jump_at=None,
    gps_gap=None,
    gps_rate=5.0,
    hdop=0.9,
):
    """East at 10 m/s: CAN speed 50 Hz, steering 100 Hz, RMC+GGA at gps_rate; optional jump (a
    second one of the same size from ``second_jump_at``) or gap."""
    db = load_dbc(profile.dbc_path)
    frame = LocalFrame(LAT0, LON0)
    items = []
    for k in range(int(seconds * 100)):
        t = T0 + k / 100
        if k % 2 == 0:
            items.append((t, 0, encode_speed_and_steering(db, profile, speed_mps=SPEED_MPS)))
        items.append((t, 0, encode_speed_and_steering(db, profile, steering_wheel_rad=0.0)))
    for k in range(int(seconds * gps_rate)):
        t = T0 + k / gps_rate
        if gps_gap and gps_gap[0] <= t - T0 < gps_gap[1]:
            continue
        x = SPEED_MPS * (t - T0) + 0.4 * math.sin(k * 1.7)  # a little deterministic receiver noise
        y = 0.4 * math.cos(k * 2.3) + (jump_m if jump_at is not None and t - T0 >= jump_at else 0.0)
        y += jump_m if second_jump_at is not None and t - T0 >= second_jump_at else 0.0
        lat, lon = frame.to_latlon(x, y)
        for line in format_fix(t, lat, lon, speed_mps=SPEED_MPS, course_deg=90.0, hdop=hdop):
            items.append((t, 1, line))
    items.sort(key=lambda item: (item[0], item[1]))
    return items


def run(engine, items):
    events = list(engine.start(items[0][0]))
    for t, kind, payload in items:
        if kind == 0:
            events += engine.feed_frame(payload[0], payload[1], t)
        else:
            events += engine.feed_sentence(payload)
    events.append(engine.finish())
    return events


def make_engine(profile, **kw):
    return Engine(profile=profile, decoder=FrameDecoder(profile), **kw)


def the_filter(engine):
    """The EKF of an engine that runs the estimator's pipeline."""
    assert isinstance(engine.pipeline, EstimatorPipeline)
    assert engine.pipeline.estimator.filter is not None
    return engine.pipeline.estimator.filter


def test_clean_drive_gives_no_alert_and_small_error(demo_profile):
    events = run(make_engine(demo_profile), straight_drive(demo_profile))
    assert isinstance(events[0], Started)
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    summary = events[-1]
    assert isinstance(summary, Summary)
    assert summary.counts["fixes"] == 300 and summary.counts["bad_inputs"] == 0
    assert summary.reconstruction_error_m["max"] < 2.0


@pytest.mark.parametrize("method,fixes_needed", [("kinematic", 10), ("regression", 1)])
def test_jump_is_detected_by_the_paper_rule(demo_profile, method, fixes_needed):
    events = run(
        make_engine(demo_profile, method=method), straight_drive(demo_profile, jump_at=40.0)
    )
    alarms = [e for e in events if isinstance(e, SpoofingDetected)]
    assert len(alarms) == 1
    alarm = alarms[0]
    # The n-th fix over the threshold, at 5 Hz.
    assert alarm.time - T0 == pytest.approx(40.0 + (fixes_needed - 1) / 5.0, abs=1e-6)
    assert alarm.distance_m == pytest.approx(50.0, abs=2.0)
    assert alarm.method == method and alarm.detector == "paper" and alarm.test == "distance"
    # What disagreed, in metres, and what the car did: it drove straight on.
    assert alarm.disagreement.position_offset_m == pytest.approx(alarm.distance_m, abs=1e-9)
    assert alarm.disagreement.manoeuvre == "straight"
    # The reconstruction stayed on the road (y = 0) while GPS jumped north.
    frame = LocalFrame(LAT0, LON0)
    x, y = frame.to_xy(alarm.reconstructed.lat, alarm.reconstructed.lon)
    assert abs(y) < 2.0 and x == pytest.approx(SPEED_MPS * (alarm.time - T0), abs=2.0)
    assert events[-1].counts["alerts"] == 1


def test_outage_gives_lost_restored_and_reconstructed_positions(demo_profile):
    engine = make_engine(demo_profile, positions=True)
    events = run(engine, straight_drive(demo_profile, gps_gap=(30.0, 45.0)))
    lost = [e for e in events if isinstance(e, GpsLost)]
    restored = [e for e in events if isinstance(e, GpsRestored)]
    assert len(lost) == 1 and len(restored) == 1
    assert lost[0].time - lost[0].last_fix_time == pytest.approx(3.0, abs=0.02)
    assert restored[0].outage_s == pytest.approx(15.2, abs=1e-6)
    rec = [e for e in events if isinstance(e, Position) and e.source == "reconstructed"]
    # 1 Hz from the loss to the restore.
    assert 11 <= len(rec) <= 13
    assert all(b.time - a.time == pytest.approx(1.0, abs=0.011) for a, b in itertools.pairwise(rec))
    frame = LocalFrame(LAT0, LON0)
    for p in rec:  # dead reckoning keeps the car on its road
        x, y = frame.to_xy(p.lat, p.lon)
        assert x == pytest.approx(SPEED_MPS * (p.time - T0), abs=2.0) and abs(y) < 2.0
    assert not [e for e in events if isinstance(e, SpoofingDetected)]


def test_bad_input_is_counted_never_fatal(demo_profile):
    items = straight_drive(demo_profile, seconds=20.0)
    speed_id = items[0][2][0]
    junk = [
        (T0 + 5.0, 0, (speed_id, b"\x01\x02")),  # wrong DLC
        (T0 + 5.0, 0, (0x123, b"\x00" * 8)),  # unknown id
        (T0 + 6.0, 1, "$GPRMC,garbage*00"),
        (T0 + 6.0, 1, "not nmea at all"),
        (T0 + 6.0, 1, "$GPRMC,,V,,,,,,,,,,N*53"),
    ]
    items = sorted(items + junk, key=lambda i: (i[0], i[1]))
    items.insert(len(items) // 2, (T0 + 1.0, 0, items[0][2]))  # a frame from the past
    reasons = []
    engine = make_engine(
        demo_profile, on_reject=lambda src, reason, detail, n: reasons.append((src, reason))
    )
    events = run(engine, items)
    counts = events[-1].counts
    assert counts["can_wrong_dlc"] == 1 and counts["can_unknown_id"] == 1
    assert (
        counts["nmea_bad_checksum"] + counts["nmea_parse_error"] == 2 and counts["nmea_no_fix"] == 1
    )
    assert counts["can_time_backwards"] == 1
    assert counts["bad_inputs"] == 4  # unknown ids and no-fix epochs are not "bad"
    assert ("can", "time_backwards") in reasons and ("nmea", "no_fix") in reasons
    assert counts["fixes"] == 100
    assert engine.unaccounted() == dict.fromkeys(
        ("frames", "samples", "sentences", "fixes", "reports", "ubx"), 0
    )


def test_same_input_same_output(demo_profile):
    items = straight_drive(demo_profile, seconds=30.0, jump_at=20.0)
    a = [e.to_json() for e in run(make_engine(demo_profile, positions=True), items)]
    b = [e.to_json() for e in run(make_engine(demo_profile, positions=True), items)]
    assert a == b and len(a) > 100


def test_can_outage_leaves_fixes_untested_then_re_anchors(demo_profile):
    items = [
        i
        for i in straight_drive(demo_profile, seconds=60.0)
        if not (i[1] == 0 and 30.0 <= i[0] - T0 < 35.0)
    ]  # CAN silent for 5 s
    events = run(make_engine(demo_profile, consecutive=1), items)
    counts = events[-1].counts
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    assert counts["can_outages"] == 1
    assert 22 <= counts["fixes_without_can"] <= 23  # from 0.5 s after the last frame, at 5 Hz


@pytest.mark.parametrize("detector", ["consistency", "paper"])
def test_a_can_outage_while_latched_ends_the_alarm_and_the_next_jump_is_caught(
    demo_profile, detector
):
    """GPS jumps 50 m at 20 s and the alarm latches; CAN is silent 30-38 s, after which the
    reconstruction does not vouch for the car: the alarm ends at the first fix with CAN again,
    saying why, the estimate starts from GPS, and a second jump at 60 s is an alarm again."""
    items = [
        i
        for i in straight_drive(demo_profile, seconds=90.0, jump_at=20.0, second_jump_at=60.0)
        if not (i[1] == 0 and 30.0 <= i[0] - T0 < 38.0)
    ]
    events = run(make_engine(demo_profile, detector_name=detector, consecutive=1), items)
    alarms = [e.time - T0 for e in events if isinstance(e, SpoofingDetected)]
    cleared = [e for e in events if isinstance(e, SpoofingCleared)]
    assert len(cleared) == 1
    reason = cleared[0].reason
    assert reason.cause == "reconstruction_lost"
    assert reason.can_outage_s == pytest.approx(8.0, abs=0.05)
    assert 38.0 <= cleared[0].time - T0 <= 39.0
    # GPS is trusted as at start-up: not called consistent before a fix is tested again.
    states = [
        (e.state, e.reason)
        for e in events
        if isinstance(e, IntegrityState) and cleared[0].time <= e.time < T0 + 60.0
    ]
    assert states == [("UNKNOWN", "no_fix_tested"), ("OK", "consistent")]
    assert len(alarms) == 2 and alarms[0] < 21.0 and 60.0 <= alarms[1] <= 63.0
    assert events[-1].counts["can_outages"] == 1


@pytest.mark.parametrize("method", ["kinematic", "regression"])
def test_short_can_outage_is_no_false_alarm(demo_profile, method):
    # Shorter than can_timeout_s: no re-anchoring, but fixes must not meet a pose that stopped
    # moving.
    items = [
        i
        for i in straight_drive(demo_profile, seconds=40.0)
        if not (i[1] == 0 and 20.0 <= i[0] - T0 < 21.8)
    ]
    events = run(make_engine(demo_profile, method=method), items)
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    assert "can_outages" not in events[-1].counts and events[-1].counts["fixes_without_can"] >= 6


def test_every_epoch_has_one_position_and_suspect_ones_are_reconstructed(demo_profile):
    events = run(
        make_engine(demo_profile, positions=True),
        straight_drive(demo_profile, seconds=60.0, jump_at=40.0),
    )
    alarm = next(e for e in events if isinstance(e, SpoofingDetected))
    positions = [e for e in events if isinstance(e, Position)]
    before = [p for p in positions if p.time < T0 + 40.0 - 1e-6]
    suspect = [p for p in positions if T0 + 40.0 - 1e-6 <= p.time < alarm.time]
    assert all(p.source == "gps" for p in before) and len(before) == 200
    assert len(suspect) == 9 and all(
        p.source == "reconstructed" for p in suspect
    )  # the 9 fixes before the 10th
    after = [p for p in positions if p.time > alarm.time]
    assert after and all(p.source == "reconstructed" for p in after)


def test_online_learning_uses_only_vetted_fixes_and_freezes_on_an_alarm(demo_profile):
    from canspoofd.core.online_calibration import OnlineCalibrator

    learner = OnlineCalibrator(demo_profile)
    engine = make_engine(demo_profile, learner=learner)
    run(engine, straight_drive(demo_profile, seconds=60.0, jump_at=40.0))
    counts = learner.counts
    assert learner.frozen  # the jump latched the detector
    assert (
        counts["fixes_untrusted"] + counts["fixes_while_frozen"] >= 100
    )  # every fix from the jump on
    learned = learner.current()
    assert learned.spans_used > 100
    assert learned.updated_time < T0 + 40.0  # nothing learned from the jump on


# -- the consistency detector on the estimator -------------------------------------------------


def live_drive(profile, *, push_at=None, push_s=2.0, degraded_after=None, jump_at=None):
    """straight_drive's car with live stamps: each sentence received 50 ms after its UTC epoch.

    push_at: from then on the receiver's clock runs push_s ahead (a time push), positions still
    true.
    degraded_after: from then on GGA says 3 satellites, and GPS also jumps 50 m (jump_at).
    """
    db = load_dbc(profile.dbc_path)
    frame = LocalFrame(LAT0, LON0)
    items = []
    for k in range(6000):
        t = T0 + k / 100
        if k % 2 == 0:
            items.append((t, 0, encode_speed_and_steering(db, profile, speed_mps=SPEED_MPS)))
        items.append((t, 0, encode_speed_and_steering(db, profile, steering_wheel_rad=0.0)))
    for k in range(300):
        t = T0 + k / 5
        x = SPEED_MPS * (t - T0) + 0.4 * math.sin(k * 1.7)
        y = 0.4 * math.cos(k * 2.3) + (50.0 if jump_at is not None and t - T0 >= jump_at else 0.0)
        utc = t + (push_s if push_at is not None and t - T0 >= push_at else 0.0)
        sats = 3 if degraded_after is not None and t - T0 >= degraded_after else 9
        for line in format_fix(
            utc, *frame.to_latlon(x, y), speed_mps=SPEED_MPS, course_deg=90.0, satellites=sats
        ):
            items.append((t + 0.05, 1, line))
    items.sort(key=lambda item: (item[0], item[1]))
    return items


def run_live(engine, items):
    events = []
    for t, kind, payload in items:
        events += (
            engine.feed_frame(payload[0], payload[1], t)
            if kind == 0
            else engine.feed_sentence(payload, t)
        )
    return events


def test_consistency_passes_a_clean_live_drive(demo_profile):
    engine = make_engine(demo_profile, detector_name="consistency", mode="live")
    assert not [
        e for e in run_live(engine, live_drive(demo_profile)) if isinstance(e, SpoofingDetected)
    ]
    assert engine.counts["fixes_tested"] > 250


def test_a_time_push_fires_the_clock_test(demo_profile):
    engine = make_engine(demo_profile, detector_name="consistency", mode="live")
    alarms = [
        e
        for e in run_live(engine, live_drive(demo_profile, push_at=40.0))
        if isinstance(e, SpoofingDetected)
    ]
    assert len(alarms) == 1 and alarms[0].test == "clock"
    # Two fixes in a row at 5 Hz (the second confirms), and the statistic is the 2 s jump over
    # 0.25 s.
    assert alarms[0].time - T0 == pytest.approx(40.2 + 0.05, abs=1e-6)
    assert (
        alarms[0].statistic == pytest.approx((2.0 / 0.25) ** 2, rel=0.05)
        and alarms[0].gate < alarms[0].statistic
    )
    assert alarms[0].disagreement.clock_offset_s == pytest.approx(2.0, abs=0.1)
    assert alarms[0].disagreement.gps_course_deg is None


def test_a_fix_the_receiver_calls_poor_teaches_nothing_but_is_still_tested(demo_profile):
    """Satellites and quality are the spoofer's to write: flagging every spoofed fix poor hides
    nothing."""
    engine = make_engine(demo_profile, detector_name="consistency", mode="live")
    events = run_live(engine, live_drive(demo_profile, degraded_after=40.0, jump_at=40.0))
    alarms = [e for e in events if isinstance(e, SpoofingDetected)]
    assert len(alarms) == 1 and alarms[0].time - T0 < 41.0
    # Every fix from 40 s on but the first, which still carries the last good epoch's GGA
    # (a fix is its RMC with the latest GGA before it).
    assert engine.counts["fixes_receiver_degraded"] == engine.counts["fixes"] - 201
    assert not engine.gps_usable


def test_a_fix_the_receiver_calls_poor_does_not_teach_the_filter(demo_profile):
    engine = make_engine(demo_profile, detector_name="consistency", mode="live")
    events = run_live(engine, live_drive(demo_profile, degraded_after=20.0))
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    assert engine.counts["fixes_receiver_degraded"] == engine.counts["fixes"] - 101
    # Nothing since 20 s updated the filter: its position variance only grew from there.
    assert the_filter(engine).P[0, 0] > 10 * demo_profile.estimator.gps_white_sigma_m**2
    assert not engine.gps_usable


def test_a_held_speed_goes_stale_while_can_is_late_under_consistency(demo_profile):
    """The car brakes at 4 m/s^2 and CAN pauses under max_can_gap_s: the fixes still test, no alarm.

    The vcan tier's case: a link deleted under a braking car leaves the held speed over 1 m/s off
    by the next fixes, so a held speed's variance must grow with its age at a car's acceleration.
    """
    db = load_dbc(demo_profile.dbc_path)
    frame = LocalFrame(LAT0, LON0)

    def speed(t):
        return max(10.0 - 4.0 * max(t - 40.0, 0.0), 2.0)

    def x(t):  # the integral of speed
        brake = min(max(t - 40.0, 0.0), 2.0)
        return 10.0 * min(t, 40.0) + 10.0 * brake - 2.0 * brake * brake + 2.0 * max(t - 42.0, 0.0)

    items = []
    for k in range(5000):
        t = k / 100
        if 40.5 <= t < 41.0:
            continue  # CAN late
        if k % 2 == 0:
            items.append(
                (T0 + t, 0, encode_speed_and_steering(db, demo_profile, speed_mps=speed(t)))
            )
        items.append(
            (T0 + t, 0, encode_speed_and_steering(db, demo_profile, steering_wheel_rad=0.0))
        )
    for k in range(500):  # 10 Hz: four fixes fall in the pause
        t = k / 10
        for line in format_fix(
            T0 + t, *frame.to_latlon(x(t), 0.0), speed_mps=speed(t), course_deg=90.0
        ):
            items.append((T0 + t, 1, line))
    items.sort(key=lambda item: (item[0], item[1]))
    engine = make_engine(demo_profile, detector_name="consistency")
    assert not [e for e in run(engine, items) if isinstance(e, SpoofingDetected)]
    assert (
        engine.counts["fixes_without_can"] <= 1
    )  # 40.6-40.9 were tested (41.0 may come before CAN)


def test_with_no_false_alarm_rate_every_fix_is_taken_and_reported(demo_profile):
    """p_false = 0 (a drive known clean, for estimating noise): a 50 m jump updates the filter, no
    alarm."""
    seen = []
    engine = make_engine(
        demo_profile,
        detector_name="consistency",
        p_false=0.0,
        on_assessment=lambda a, verdict: seen.append((a, verdict)),
    )
    events = run(engine, straight_drive(demo_profile, jump_at=30.0))
    assert not [e for e in events if isinstance(e, SpoofingDetected)]
    assert len(seen) == engine.counts["fixes_tested"] > 250
    assert {verdict.value for _, verdict in seen} == {"trusted"}
    jumped = [a for a, _ in seen if a.time - T0 >= 30.0]
    # The jump is seen (a NIS far over any gate), and then followed: the filter took it.
    assert jumped[0].innovations["position"].nis > 1000.0
    assert jumped[-1].innovations["position"].nis < 20.0
    # The bank reports every run old enough, tested or not; "horizon" is the worst of the tested.
    assert any(a.bank for a, _ in seen)
    assert all(
        a.innovations["horizon"].nis <= max(i.nis for i in a.bank)
        for a, _ in seen
        if "horizon" in a.innovations
    )


@pytest.mark.parametrize("shift_s", [0.4, -0.4])
def test_a_bus_back_with_other_timing_after_an_outage_is_no_false_alarm(demo_profile, shift_s):
    """The vcan tier's fault drive, offline: CAN is gone 40-43 s and comes back 0.4 s later or
    earlier against the receiver (in the VM the player restarts). The restarted filter must hold
    the latency as no better known than at the start: a latency kept as well known as before makes
    the speed test false-alarm at 44.4 s (0.4 s later) and 44.0 s (earlier)."""
    from dataclasses import replace

    from canspoofd.offline.replay import load_drive, replay_drive

    drive = load_drive(demo_profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea")
    s0 = drive.fixes[0].time
    kept = [
        replace(s, time=s.time + (shift_s if s.time >= s0 + 43.0 else 0.0))
        for s in drive.samples
        if s0 + 10.0 <= s.time < s0 + 80.0 and not s0 + 40.0 <= s.time < s0 + 43.0
    ]
    shifted = replace(
        drive,
        samples=sorted(kept, key=lambda s: s.time),
        fixes=[f for f in drive.fixes if s0 + 10.0 <= f.time < s0 + 80.0],
    )
    engine = Engine(profile=demo_profile, method="regression", detector_name="consistency")
    events = replay_drive(engine, shifted)
    assert engine.counts["can_outages"] == 1
    assert not [e for e in events if isinstance(e, SpoofingDetected)]


# -- hostile input: what the receiver says is the spoofer's to write ---------------------------


def _alarms(events):
    return [e for e in events if isinstance(e, SpoofingDetected)]


@pytest.mark.parametrize("field", ["lat_deg", "speed_mps", "course_deg", "hdop", "utc_time"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_fix_is_refused_at_the_door_and_detection_goes_on(demo_profile, field, value):
    from dataclasses import replace

    from canspoofd.core.nmea import NmeaParser

    engine = make_engine(demo_profile, detector_name="consistency")
    parser = NmeaParser()
    events = list(engine.start(T0))
    for t, kind, payload in straight_drive(demo_profile, jump_at=40.0, jump_m=111.0):
        if kind == 0:
            events += engine.feed_frame(payload[0], payload[1], t)
            continue
        fix = parser.feed(payload)
        if fix is not None:
            if abs(fix.time - (T0 + 30.0)) < 1e-6:
                fix = replace(fix, **{field: value})
            events += engine.feed_fix(fix)
    summary = engine.finish()
    assert summary.counts["gps_non_finite"] == 1 and summary.counts["bad_inputs"] == 1
    assert [round(a.time - T0, 1) for a in _alarms(events)] == [40.2]
    ekf = the_filter(engine)
    assert np.isfinite(ekf.s).all() and np.isfinite(ekf.P).all()
    assert "NaN" not in summary.to_json() and "Infinity" not in summary.to_json()


def test_a_non_finite_can_sample_is_refused(demo_profile):
    from canspoofd.model.samples import SpeedSample, SteeringSample

    engine = make_engine(demo_profile)
    engine.feed_sample(SpeedSample(T0, 10.0))
    assert engine.feed_sample(SpeedSample(T0 + 0.1, math.nan)) == []
    assert engine.feed_sample(SteeringSample(math.inf, 0.0)) == []
    assert engine.counts["can_non_finite"] == 2 and engine.integrator.time == T0
    assert engine.unaccounted()["samples"] == 0


@pytest.mark.parametrize(("hdop", "jump_m"), [(20.0, 30.0), (50.0, 111.0), (99.0, 30.0)])
def test_a_reported_hdop_does_not_widen_the_gate(demo_profile, hdop, jump_m):
    """A receiver's (spoofer's) HDOP may make a fix teach less; it cannot hide a jump."""
    items = straight_drive(demo_profile, jump_at=40.0, jump_m=jump_m, hdop=hdop)
    alarms = _alarms(run(make_engine(demo_profile, detector_name="consistency"), items))
    assert alarms and alarms[0].time - T0 == pytest.approx(40.2, abs=1e-6)


def test_a_clean_drive_with_a_poor_hdop_is_no_false_alarm(demo_profile):
    items = straight_drive(demo_profile, hdop=8.0)
    assert not _alarms(run(make_engine(demo_profile, detector_name="consistency"), items))


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_one_fix_dated_a_day_ahead_costs_one_fix_not_the_drive(demo_profile, detector):
    from canspoofd.core.nmea import format_sentence

    items = straight_drive(demo_profile, jump_at=40.0)
    at = next(i for i, item in enumerate(items) if item[1] == 1 and item[0] >= T0 + 30.0)
    rmc = items[at][2]
    body = rmc[1 : rmc.index("*")].split(",")
    body[9] = "020126"  # the epoch's time of day, a day later
    items.insert(at, (items[at][0], 1, format_sentence(",".join(body))))
    engine = make_engine(demo_profile, detector_name=detector)
    events = run(engine, items)
    counts = events[-1].counts
    assert counts["gps_time_implausible"] == 1 and counts.get("gps_time_backwards", 0) == 0
    assert _alarms(events) and 40.0 <= _alarms(events)[0].time - T0 < 43.0
    assert engine.unaccounted() == dict.fromkeys(
        ("frames", "samples", "sentences", "fixes", "reports", "ubx"), 0
    )


@pytest.mark.parametrize("push_s", [86400.0, 10 * 86400.0, -86400.0])
def test_a_live_time_push_of_a_day_is_seen_at_once_and_breaks_nothing(demo_profile, push_s):
    engine = make_engine(demo_profile, detector_name="consistency", mode="live")
    rejects = []
    engine.on_reject = lambda src, reason, detail, n: rejects.append((src, reason))
    events = run_live(engine, live_drive(demo_profile, push_at=40.0, push_s=push_s))
    alarms = _alarms(events)
    assert len(alarms) == 1 and alarms[0].test == "clock"
    assert alarms[0].time - T0 == pytest.approx(40.25, abs=1e-6)
    assert not rejects
    assert np.isfinite(the_filter(engine).s).all()


def test_a_hostile_fix_does_not_poison_what_the_car_learns(demo_profile):
    """The learner's figures after a drive with a NaN and an infinite fix equal those without
    them."""
    from dataclasses import replace

    from canspoofd.core.nmea import NmeaParser
    from canspoofd.core.online_calibration import OnlineCalibrator

    def learned(poison):
        learner = OnlineCalibrator(demo_profile)
        engine = make_engine(demo_profile, detector_name="consistency", learner=learner)
        parser = NmeaParser()
        for t, kind, payload in straight_drive(demo_profile, seconds=60.0):
            if kind == 0:
                engine.feed_frame(payload[0], payload[1], t)
            elif (fix := parser.feed(payload)) is not None:
                if poison and abs(fix.time - (T0 + 20.0)) < 1e-6:
                    engine.feed_fix(replace(fix, course_deg=math.nan, speed_mps=math.inf))
                    continue
                engine.feed_fix(fix)
        return learner.current()

    clean, poisoned = learned(False), learned(True)
    assert poisoned.spans_used > 100
    assert poisoned.steering_ratio == pytest.approx(clean.steering_ratio, rel=1e-3)
    assert poisoned.speed_scale == pytest.approx(clean.speed_scale, rel=1e-3)
    assert poisoned.steering_offset_deg == pytest.approx(clean.steering_offset_deg, abs=0.01)


@pytest.mark.parametrize("ahead_s", [1e11 - T0, 86400.0, 5.0])
def test_forged_can_stamps_that_confirm_each_other_cost_a_quarter_second_not_the_drive(
    demo_profile, ahead_s
):
    """Two frames stamped far ahead confirm each other; the bus that goes on behind them wins
    back."""
    items = straight_drive(demo_profile, jump_at=40.0)
    at = next(i for i, item in enumerate(items) if item[0] >= T0 + 20.0)
    items[at:at] = [
        (T0 + 20.0 + ahead_s, 0, items[at][2]),
        (T0 + 20.0 + ahead_s + 0.01, 0, items[at][2]),
    ]
    engine = make_engine(demo_profile, detector_name="consistency")
    events = list(engine.start(T0))
    for t, kind, payload in items:
        events += (
            engine.feed_frame(payload[0], payload[1], t)
            if kind == 0
            else engine.feed_sentence(payload)
        )
    counts = engine.finish().counts
    assert counts["can_clock_steps"] == 1 and counts["can_time_backwards"] == CLOCK_STEP_SAMPLES - 1
    assert _alarms(events) and 40.0 <= _alarms(events)[0].time - T0 < 43.0
    assert engine.unaccounted() == dict.fromkeys(
        ("frames", "samples", "sentences", "fixes", "reports", "ubx"), 0
    )


def test_a_lone_frame_from_the_past_is_one_time_backwards(demo_profile):
    items = straight_drive(demo_profile, seconds=30.0)
    items.insert(len(items) // 2, (T0 + 1.0, 0, items[0][2]))
    events = run(make_engine(demo_profile, detector_name="consistency"), items)
    assert (
        events[-1].counts["can_time_backwards"] == 1 and "can_clock_steps" not in events[-1].counts
    )


def test_a_bus_clock_stepped_back_during_an_alarm_forwards_no_spoofed_fix(demo_profile):
    """The paper's alarm is latched when the bus's clock steps 0.3 s back: the pose starts again,
    and while the alarm holds no fix is passed on as a GPS position."""
    items = [
        (t - 0.3 if kind == 0 and t >= T0 + 50.0 else t, kind, payload)
        for t, kind, payload in straight_drive(demo_profile, jump_at=40.0)
    ]
    engine = make_engine(demo_profile, positions=True)
    events = run(engine, items)
    alarm = _alarms(events)[0]
    assert events[-1].counts["can_clock_steps"] == 1
    assert engine.detector.latched and not engine.gps_trusted
    assert not [e for e in events if isinstance(e, SpoofingCleared)]
    forwarded = [e for e in events if isinstance(e, Position) and e.time > alarm.time]
    assert forwarded and not [p for p in forwarded if p.source == "gps"]


def test_a_bus_clock_step_during_a_consistency_alarm_ends_it_as_lost_not_as_consistent(
    demo_profile,
):
    """GPS jumps 50 m at 40 s and stays; the CAN log's clock steps 0.3 s back at 50 s. The filter
    starts again from the fixes, which are the ones in doubt: its first test ends the alarm as
    ``reconstruction_lost`` (GPS trusted as at start-up), never as consistent with the car; a
    second jump at 80 s is caught."""
    items = [
        (t - 0.3 if kind == 0 and t >= T0 + 50.0 else t, kind, payload)
        for t, kind, payload in straight_drive(
            demo_profile, seconds=120.0, jump_at=40.0, second_jump_at=80.0
        )
    ]
    events = run(make_engine(demo_profile, detector_name="consistency"), items)
    assert events[-1].counts["can_clock_steps"] == 1
    cleared = [e for e in events if isinstance(e, SpoofingCleared)]
    assert len(cleared) == 1 and 50.0 <= cleared[0].time - T0 <= 52.0
    reason = cleared[0].reason
    assert reason.cause == "reconstruction_lost" and reason.can_outage_s is None
    assert reason.tests == () and reason.fixes == 0
    alarms = [e.time - T0 for e in _alarms(events)]
    assert len(alarms) == 2 and alarms[0] < 41.0 and 80.0 <= alarms[1] <= 83.0


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_each_detector_name_builds_its_pipeline_behind_one_interface(demo_profile, detector):
    from canspoofd.core.engine import DETECTORS, METHODS, build_pipeline
    from canspoofd.core.paper.pipeline import PaperPipeline
    from canspoofd.core.pipeline import FixTest, Verdict

    assert METHODS == ("kinematic", "regression") and DETECTORS == ("paper", "consistency")
    engine = make_engine(demo_profile, detector_name=detector)
    kind = PaperPipeline if detector == "paper" else EstimatorPipeline
    assert type(engine.pipeline) is kind and engine.detector is engine.pipeline.detector
    # Nothing to test against before CAN and the first fixes: no verdict, nothing to predict.
    assert engine.pipeline.test(GpsFix(T0, LAT0, LON0), 0.0, 0.0, 0.0) == FixTest(None)
    assert engine.pipeline.pose_at(T0) is None
    events = run(engine, straight_drive(demo_profile, jump_at=40.0))
    assert _alarms(events) and engine.detector.latched
    assert engine.detector.test == ("distance" if detector == "paper" else "position")
    assert engine.detector.statistic > engine.detector.gate > 0.0
    assert engine.pipeline.pose_at(T0 + 60.0) is not None
    assert Verdict.CLEARED.trusted and not Verdict.SPOOFED.trusted
    with pytest.raises(ValueError, match="unknown detector"):
        build_pipeline(demo_profile, "kinematic", "nearest", engine.integrator)


def test_an_assessment_hook_set_after_the_start_sees_every_tested_fix(demo_profile):
    engine = make_engine(demo_profile, detector_name="consistency")
    seen = []
    engine.on_assessment = lambda assessment, verdict: seen.append(verdict)
    events = run(engine, straight_drive(demo_profile, seconds=20.0))
    assert seen and len(seen) == events[-1].counts["fixes_tested"]


def test_a_reset_integrator_is_a_new_one(demo_profile):
    from canspoofd.core.engine import build_model
    from canspoofd.core.paper.integrator import StreamingIntegrator
    from canspoofd.model.samples import SpeedSample, SteeringSample

    def fed(integrator):
        for k in range(100):
            integrator.feed(SpeedSample(T0 + k * 0.02, 10.0))
            integrator.feed(SteeringSample(T0 + k * 0.02 + 0.01, 0.3))
        return integrator

    used = fed(StreamingIntegrator(build_model(demo_profile, "kinematic")))
    assert used.odometer_m > 0.0 and used.pose.heading_rad != 0.0
    used.reset()
    fresh = StreamingIntegrator(build_model(demo_profile, "kinematic"))
    assert used == fresh and fed(used) == fed(fresh)


@pytest.mark.parametrize(
    "speed_mps,steering_wheel_rad,doing",
    [
        (10.0, 0.3, "turning left"),  # counter-clockwise: yaw rate 10 sin(0.3 / r) / l, 5 deg/s
        (10.0, -0.3, "turning right"),
        (10.0, 0.05, "straight"),  # 0.9 deg/s: under the 2 deg/s of a turn
        (0.2, 0.3, "stopped"),
    ],
)
def test_what_the_car_is_doing_is_its_yaw_rate_and_speed(
    demo_profile, speed_mps, steering_wheel_rad, doing
):
    from canspoofd.core.engine import build_model
    from canspoofd.core.paper.integrator import StreamingIntegrator
    from canspoofd.core.pipeline import manoeuvre
    from canspoofd.model.samples import SpeedSample, SteeringSample

    integrator = StreamingIntegrator(build_model(demo_profile, "kinematic"))
    assert integrator.yaw_rate_rad_per_s is None
    assert manoeuvre(integrator.speed_mps, integrator.yaw_rate_rad_per_s) is None
    integrator.feed(SpeedSample(T0, speed_mps))
    integrator.feed(SteeringSample(T0 + 0.01, steering_wheel_rad))
    yaw_rate = integrator.yaw_rate_rad_per_s
    phi = steering_wheel_rad / demo_profile.steering_ratio
    assert yaw_rate == pytest.approx(speed_mps * math.sin(phi) / demo_profile.wheelbase_m)
    assert manoeuvre(integrator.speed_mps, yaw_rate) == doing


def test_the_estimator_reports_what_it_learns_as_calibration_events(demo_profile):
    from dataclasses import replace

    from canspoofd.model.events import Calibration
    from canspoofd.offline.replay import load_drive, replay_drive

    drive = load_drive(demo_profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea")
    # The demo car's profile, as a spec sheet would give it: every prior is the wide one.
    profile = replace(demo_profile, calibrated=frozenset())
    engine = Engine(profile=profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    calibrations = [e for e in events if isinstance(e, Calibration)]
    assert calibrations, "no calibration event on a 3-minute urban drive"
    first, last = calibrations[0], calibrations[-1]
    assert set(last.figures) == {
        "steering_ratio",
        "steering_offset_deg",
        "speed_scale",
        "gps_latency_s",
    }
    # Learning narrows the spec sheet's uncertainty, and the events say when a figure converged.
    for name in ("steering_ratio", "speed_scale"):
        assert last.figures[name].sigma < first.figures[name].sigma
    assert "speed_scale" in last.converged
    # The simulator's car is the demo profile: what is learned is close to it.
    assert last.figures["steering_ratio"].value == pytest.approx(12.4, rel=0.05)
    assert last.figures["speed_scale"].value == pytest.approx(1.0, abs=0.01)
    # The summary holds the state at the end: at least as well known as the last event's.
    final = engine.finish().calibration
    assert set(final) == set(last.figures)
    assert all(final[k].sigma <= last.figures[k].sigma + 1e-12 for k in final)


def test_what_the_online_learner_learns_drives_the_dead_reckoning_at_once(demo_profile):
    """A spec sheet's ratio 15 on the simulator's 12.4 car: the paper's integrator runs on the
    learned figures from the first valid estimate on, without a restart."""
    from dataclasses import replace

    from canspoofd.core.online_calibration import OnlineCalibrator
    from canspoofd.model.events import Calibration
    from canspoofd.offline.replay import load_drive, replay_drive

    drive = load_drive(demo_profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea")
    wrong = replace(demo_profile, steering_ratio=15.0, calibrated=frozenset())
    engine = Engine(profile=wrong, detector_name="paper", learner=OnlineCalibrator(wrong))
    events = replay_drive(engine, drive)
    assert engine.counts["calibration_applied"] >= 1
    assert engine.integrator.model.steering_ratio == pytest.approx(12.4, rel=0.05)
    online = [e for e in events if isinstance(e, Calibration) and e.source == "online"]
    assert online and "steering_ratio" in online[-1].converged
    assert online[-1].figures["steering_ratio"].value == pytest.approx(12.4, rel=0.05)


def _glitched(demo_profile, *, offset_m: float, until_s: float | None, name: str = "clean_urban"):
    """A clean drive with every fix from 60 s (to ``until_s``) moved ``offset_m`` north: a jump the
    spoofer then holds while following the true motion, or a receiver's glitch that ends."""
    from dataclasses import replace

    from canspoofd.offline.replay import load_drive

    drive = load_drive(demo_profile, FIXTURES / f"{name}.log", FIXTURES / f"{name}.nmea")
    t0 = drive.fixes[0].time
    north_deg = offset_m / 111_320.0

    def moved(f):
        on = f.time - t0 >= 60.0 and (until_s is None or f.time - t0 < until_s)
        return replace(f, lat_deg=f.lat_deg + north_deg) if on else f

    return t0, replace(drive, fixes=[moved(f) for f in drive.fixes])


def test_a_spoofer_who_jumps_and_then_follows_the_true_motion_is_never_re_trusted(demo_profile):
    from canspoofd.offline.replay import replay_drive

    # The poor-model car: a gate grown with its covariance passes 35 m within seconds.
    profile = _poor_model(demo_profile)
    t0, drive = _glitched(profile, offset_m=35.0, until_s=None, name="clean_highway")
    engine = Engine(profile=profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    assert detected and 60.0 <= detected[0].time - t0 <= 63.0
    assert not [e for e in events if isinstance(e, SpoofingCleared)]
    # The reconstruction stopped vouching within the drive's remaining two minutes, and from then
    # on no fix counted toward clearing.
    assert engine.pipeline.detector.unvouched_fixes > 0


def test_a_receiver_glitch_clears_once_gps_agrees_with_a_reconstruction_that_vouches(demo_profile):
    from canspoofd.offline.replay import replay_drive

    _, drive = _glitched(demo_profile, offset_m=40.0, until_s=61.0)
    engine = Engine(profile=demo_profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    cleared = [e for e in events if isinstance(e, SpoofingCleared)]
    assert detected and cleared and cleared[0].time - detected[0].time <= 60.0
    reason = cleared[0].reason
    assert reason.consistent_s >= 10.0 and "position" in reason.tests
    assert reason.offset_m is not None and reason.offset_m < 30.0
    assert reason.reconstruction_sigma_m <= reason.vouch_sigma_m


def _poor_model(demo_profile):
    """A car whose model is poor (30 % of its yaw rate, 0.2 m^2 of slip per metre): its
    reconstruction's covariance grows within seconds of the last trusted fix."""
    from dataclasses import replace

    poor = replace(demo_profile.estimator, yaw_model_rel=0.3, slip_m2_per_m=0.2)
    return replace(demo_profile, estimator=poor)


def test_a_false_alarm_clears_on_a_car_whose_dead_reckoning_soon_stops_vouching(demo_profile):
    """A 1 s receiver glitch on the poor-model car: its dead reckoning stops vouching within
    seconds of the alarm, but the probation run takes each later fix that agrees with it, so it
    still vouches when the fixes have agreed for ``clear_s``."""
    from canspoofd.offline.replay import replay_drive

    profile = _poor_model(demo_profile)
    _, drive = _glitched(profile, offset_m=40.0, until_s=61.0, name="clean_highway")
    engine = Engine(profile=profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    cleared = [e for e in events if isinstance(e, SpoofingCleared)]
    assert len(detected) == 1 and len(cleared) == 1
    assert cleared[0].time - detected[0].time <= 60.0
    reason = cleared[0].reason
    assert reason.offset_m is not None and reason.offset_m < 30.0
    assert reason.reconstruction_sigma_m <= reason.vouch_sigma_m
    # The published reconstruction took no fix meanwhile: it is further off GPS than the run that
    # judged the fixes.
    assert cleared[0].distance_m > reason.offset_m


@pytest.mark.parametrize("offset_m", [30.0, 60.0])
def test_on_that_car_a_jump_held_with_the_true_motion_is_still_never_re_trusted(
    demo_profile, offset_m
):
    from canspoofd.offline.replay import replay_drive

    profile = _poor_model(demo_profile)
    t0, drive = _glitched(profile, offset_m=offset_m, until_s=None, name="clean_highway")
    engine = Engine(profile=profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    assert detected and 60.0 <= detected[0].time - t0 <= 63.0
    assert not [e for e in events if isinstance(e, SpoofingCleared)]
    # The probation run learned nothing from the jumped fixes, stopped vouching, and was dropped.
    assert engine.pipeline.estimator.probation is None
    assert engine.pipeline.detector.unvouched_fixes > 0


def test_a_receiver_step_under_the_promised_jump_is_alarmed_then_re_trusted_with_its_size(
    demo_profile,
):
    """A receiver whose position steps 15 m and holds there (as the IDF car's logger does by
    5-9 m): the step raises an alarm, and GPS is trusted again once the fixes after it have agreed
    with the car for ``clear_s``, the step named in the reason."""
    from canspoofd.offline.replay import replay_drive

    t0, drive = _glitched(demo_profile, offset_m=15.0, until_s=None, name="clean_highway")
    engine = Engine(profile=demo_profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    cleared = [e for e in events if isinstance(e, SpoofingCleared)]
    assert len(detected) == 1 and 60.0 <= detected[0].time - t0 <= 63.0
    assert len(cleared) == 1 and cleared[0].time - detected[0].time <= 15.0
    reason = cleared[0].reason
    assert reason.step_m == pytest.approx(15.0, abs=3.0)
    assert reason.offset_m is not None and reason.offset_m < 5.0


@pytest.mark.parametrize("offset_m", [30.0, 45.0])
def test_a_jump_of_the_promised_size_is_never_a_step(demo_profile, offset_m):
    from canspoofd.offline.replay import replay_drive

    t0, drive = _glitched(demo_profile, offset_m=offset_m, until_s=None, name="clean_highway")
    engine = Engine(profile=demo_profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e for e in events if isinstance(e, SpoofingDetected)]
    assert len(detected) == 1 and 60.0 <= detected[0].time - t0 <= 63.0
    assert not [e for e in events if isinstance(e, SpoofingCleared)]
    assert engine.pipeline.detector.step_m is None


def test_after_a_cleared_false_alarm_the_next_attack_is_still_caught(demo_profile):
    """A 1 s receiver glitch at 60 s raises and clears an alarm; a 30 m jump at 120 s, held, is
    caught as quickly as on a drive that never had the glitch."""
    from dataclasses import replace

    from canspoofd.offline.replay import replay_drive

    t0, drive = _glitched(demo_profile, offset_m=40.0, until_s=61.0)
    north_deg = 30.0 / 111_320.0
    drive = replace(
        drive,
        fixes=[
            replace(f, lat_deg=f.lat_deg + north_deg) if f.time - t0 >= 120.0 else f
            for f in drive.fixes
        ],
    )
    engine = Engine(profile=demo_profile, detector_name="consistency")
    events = replay_drive(engine, drive)
    detected = [e.time - t0 for e in events if isinstance(e, SpoofingDetected)]
    cleared = [e.time - t0 for e in events if isinstance(e, SpoofingCleared)]
    assert len(detected) == 2 and len(cleared) == 1
    assert detected[0] < cleared[0] < 120.0 <= detected[1] <= 123.0


def _states(events):
    return [(e.time, e.state, e.reason) for e in events if e.kind == "state"]


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_the_integrity_state_is_ok_once_on_a_clean_drive(demo_profile, detector):
    events = run(make_engine(demo_profile, detector_name=detector), straight_drive(demo_profile))
    states = _states(events)
    assert [s[1:] for s in states] == [("OK", "consistent")]
    assert events[-1].state == "OK"


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_an_alarm_is_mitigated_at_its_own_time_and_detected_when_can_goes(demo_profile, detector):
    items = straight_drive(demo_profile, seconds=60.0, jump_at=30.0)
    # CAN ends at 45 s while the (spoofed) fixes go on: nothing left to publish in GPS's place.
    items = [item for item in items if item[1] == 1 or item[0] - T0 < 45.0]
    events = run(make_engine(demo_profile, detector_name=detector), items)
    alarm = next(e for e in events if e.kind == "spoofing_detected")
    states = _states(events)
    assert ("MITIGATED", "spoofing_detected") in [s[1:] for s in states]
    assert next(s for s in states if s[1] == "MITIGATED")[0] == alarm.time
    detected = [s for s in states if s[1] == "DETECTED"]
    assert len(detected) == 1 and detected[0][2] == "no_reconstruction"
    assert 45.0 <= detected[0][0] - T0 <= 46.0
    assert events[-1].state == "DETECTED"
    # One event per change: no state repeats the one before it.
    assert all(a[1] != b[1] for a, b in itertools.pairwise(states))


def test_a_gps_outage_is_unknown_and_ok_again_after_the_hold(demo_profile):
    items = straight_drive(demo_profile, seconds=60.0, gps_gap=(20.0, 32.0))
    events = run(make_engine(demo_profile, detector_name="consistency"), items)
    lost = next(e for e in events if e.kind == "gps_lost")
    restored = next(e for e in events if e.kind == "gps_restored")
    states = _states(events)
    assert [s[1:] for s in states] == [
        ("OK", "consistent"),
        ("UNKNOWN", "gps_lost"),
        ("OK", "consistent"),
    ]
    assert states[1][0] == lost.time
    assert restored.time + 1.0 <= states[2][0] <= restored.time + 1.0 + 0.2 + 1e-9


@pytest.mark.parametrize("detector", ["consistency", "paper"])
def test_after_a_can_outage_gps_is_not_called_consistent_before_a_fix_is_tested_again(
    demo_profile, detector
):
    """CAN is silent 30-35 s: the pose starts again, and the integrity state is not OK before the
    pipeline has tested a fix on the new pose (the paper's track first warms up on a few fixes)."""
    items = [
        i
        for i in straight_drive(demo_profile, seconds=60.0)
        if not (i[1] == 0 and 30.0 <= i[0] - T0 < 35.0)
    ]
    engine = make_engine(demo_profile, detector_name=detector, record_trace=True)
    events = run(engine, items)
    retested = min(p.time for p in engine.trace if p.time > T0 + 35.0)
    after = [e for e in events if isinstance(e, IntegrityState) and e.time > T0 + 30.0]
    assert (after[0].state, after[0].reason) == ("UNKNOWN", "no_can")
    ok = [e for e in after if e.state == "OK"]
    assert ok and ok[0].time >= retested
