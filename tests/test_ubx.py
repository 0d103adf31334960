"""The receiver's own integrity flags: UBX made by pyubx2, decoded, fused into the verdict."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyubx2 import GET, UBXMessage

from canspoofd.core.engine import RECEIVER_HOLD_S, Engine
from canspoofd.core.ubx import JAMMING, SPOOFING, decode_ubx
from canspoofd.errors import UbxRejected
from canspoofd.model.samples import ReceiverStatus
from canspoofd.sources.nmea_source import _fletcher, _LineSplitter
from test_engine import T0, make_engine, run, straight_drive


def nav_status(spoof: int) -> bytes:
    return UBXMessage(
        "NAV", "NAV-STATUS", GET, gpsFix=3, gpsFixOk=1, spoofDetState=spoof
    ).serialize()


def sec_sig(spoof: int, jam: int, *, enabled: int = 1) -> bytes:
    return UBXMessage(
        "SEC",
        "SEC-SIG",
        GET,
        version=1,
        jamDetEnabled=enabled,
        jammingState=jam,
        spfDetEnabled=enabled,
        spoofingState=spoof,
    ).serialize()


def mon_hw(jam: int, ind: int) -> bytes:
    return UBXMessage("MON", "MON-HW", GET, jammingState=jam, jamInd=ind).serialize()


def mon_rf(blocks: list[tuple[int, int]]) -> bytes:
    fields = {"version": 0, "nBlocks": len(blocks)}
    for k, (jam, ind) in enumerate(blocks, start=1):
        fields |= {f"blockId_{k:02d}": k - 1, f"jammingState_{k:02d}": jam, f"jamInd_{k:02d}": ind}
    return UBXMessage("MON", "MON-RF", GET, **fields).serialize()


@pytest.mark.parametrize("state", range(4))
def test_nav_status_spoofing_states(state):
    status = decode_ubx(nav_status(state), 5.0)
    assert status == ReceiverStatus(5.0, "NAV-STATUS", spoofing=SPOOFING[state])


@given(st.integers(0, 3), st.integers(0, 3), st.integers(0, 1))
def test_sec_sig_says_only_what_it_has_enabled(spoof, jam, enabled):
    status = decode_ubx(sec_sig(spoof, jam, enabled=enabled), 1.0)
    assert status is not None and status.message == "SEC-SIG"
    assert status.spoofing == (SPOOFING[spoof] if enabled else "unknown")
    assert status.jamming == (JAMMING[jam] if enabled else "unknown")


@given(st.integers(0, 3), st.integers(0, 255))
def test_mon_hw_jamming_and_its_indicator(jam, ind):
    status = decode_ubx(mon_hw(jam, ind), 1.0)
    assert status is not None and (status.jamming, status.jam_indicator) == (JAMMING[jam], ind)


def test_mon_rf_takes_the_worst_block():
    status = decode_ubx(mon_rf([(1, 10), (3, 250), (2, 40)]), 1.0)
    assert status is not None and (status.jamming, status.jam_indicator) == ("critical", 250)


def test_other_messages_say_nothing():
    pvt = UBXMessage("NAV", "NAV-PVT", GET).serialize()
    assert decode_ubx(pvt, 1.0) is None


def frame(msg_class: int, msg_id: int, payload: bytes) -> bytes:
    body = bytes([msg_class, msg_id]) + len(payload).to_bytes(2, "little") + payload
    return b"\xb5\x62" + body + _fletcher(body)


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([(0x01, 0x03), (0x27, 0x09), (0x0A, 0x09), (0x0A, 0x38)]),
    st.binary(max_size=120),
)
def test_any_payload_of_an_integrity_message_is_a_status_or_a_counted_rejection(ident, payload):
    """The spoofer writes the payload: a wrong length or field is UbxRejected, never a crash."""
    try:
        status = decode_ubx(frame(*ident, payload), 1.0)
    except UbxRejected as exc:
        assert exc.reason in ("malformed", "missing_field", "out_of_range")
        return
    assert status is None or status.message in ("NAV-STATUS", "SEC-SIG", "MON-HW", "MON-RF")


def test_the_splitter_hands_pyubx2_frames_whole():
    frames = [nav_status(2), sec_sig(1, 1), mon_hw(3, 200), mon_rf([(1, 5)])]
    splitter = _LineSplitter()
    assert splitter.feed(b"".join(f + b"$GPTXT,hi*00\r\n" for f in frames)) == ["$GPTXT,hi*00"] * 4
    assert splitter.take_frames() == frames and splitter.noise_bytes == 0


# -- fused into the verdict ----------------------------------------------------------------


def with_receiver(items, statuses):
    """The drive's items with UBX frames (kind 2) at their times."""
    merged = items + [(t, 2, f) for t, f in statuses]
    return sorted(merged, key=lambda item: (item[0], item[1]))


def run_ubx(engine: Engine, items):
    events = list(engine.start(items[0][0]))
    for t, kind, payload in items:
        if kind == 0:
            events += engine.feed_frame(payload[0], payload[1], t)
        elif kind == 1:
            events += engine.feed_sentence(payload)
        else:
            events += engine.feed_ubx(payload, t)
    events.append(engine.finish())
    return events


def alarms(events):
    return [
        (e.kind, round(e.time - T0, 3), getattr(e, "test", ""))
        for e in events
        if e.kind.startswith("spoofing")
    ]


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_a_receiver_that_says_spoofing_raises_an_alarm_of_its_own_and_holds_it(
    demo_profile, detector
):
    # A clean drive; the receiver says "spoofing indicated" every second from 20 s to 30 s.
    statuses = [(T0 + 20.0 + k, sec_sig(2, 1)) for k in range(11)]
    statuses += [(T0 + 31.0 + k, sec_sig(1, 1)) for k in range(29)]
    engine = make_engine(demo_profile, detector_name=detector)
    events = run_ubx(engine, with_receiver(straight_drive(demo_profile, seconds=60.0), statuses))
    found = alarms(events)
    assert found[0] == ("spoofing_detected", 20.0, "receiver")
    detected = next(e for e in events if e.kind == "spoofing_detected")
    assert detected.receiver.spoofing == "indicated" and detected.statistic == 2.0 == detected.gate
    # The fixes agree with the car all along, but the alarm stands until the receiver has been
    # calm for RECEIVER_HOLD_S after its last word at 30 s.
    cleared = [t for kind, t, _ in found if kind == "spoofing_cleared"]
    assert len(cleared) == 1 and cleared[0] >= 30.0 + RECEIVER_HOLD_S
    state = next(e for e in events if e.kind == "state" and e.state == "MITIGATED")
    assert state.time - T0 == pytest.approx(20.0) and state.receiver.spoofing == "indicated"
    assert engine.unaccounted()["ubx"] == 0 and events[-1].counts["receiver_alarming"] == 11


@pytest.mark.parametrize("detector", ["paper", "consistency"])
def test_a_receiver_saying_no_spoofing_never_cancels_a_kinematic_alarm(demo_profile, detector):
    items = straight_drive(demo_profile, seconds=60.0, jump_at=30.0)
    quiet = [(T0 + k, nav_status(1)) for k in range(60)]
    plain = run(make_engine(demo_profile, detector_name=detector), items)
    told = run_ubx(make_engine(demo_profile, detector_name=detector), with_receiver(items, quiet))
    assert alarms(told) == alarms(plain)
    assert [k for k, _, _ in alarms(told)] == ["spoofing_detected"]


def test_critical_jamming_is_evidence_and_a_warning_is_not(demo_profile):
    items = straight_drive(demo_profile, seconds=40.0)
    warned = run_ubx(make_engine(demo_profile), with_receiver(items, [(T0 + 20.0, mon_hw(2, 150))]))
    assert alarms(warned) == []
    jammed = run_ubx(make_engine(demo_profile), with_receiver(items, [(T0 + 20.0, mon_hw(3, 240))]))
    assert alarms(jammed)[0] == ("spoofing_detected", 20.0, "receiver")
    assert next(e for e in jammed if e.kind == "spoofing_detected").receiver.jam_indicator == 240


def test_a_receiver_alarm_before_any_fix_is_counted_not_raised(demo_profile):
    engine = make_engine(demo_profile)
    assert engine.feed_ubx(nav_status(3), T0) == []
    assert engine.counts["receiver_alarming_before_a_fix"] == 1


def test_every_ubx_frame_is_counted_once(demo_profile):
    engine = make_engine(demo_profile)
    pvt = UBXMessage("NAV", "NAV-PVT", GET).serialize()
    bad = frame(0x27, 0x09, b"\x01")  # SEC-SIG cut short
    for payload in (pvt, bad, nav_status(1), mon_rf([(1, 1)])):
        engine.feed_ubx(payload, T0)
    engine.feed_ubx(nav_status(1), math.nan)
    assert engine.counts["ubx_frames"] == 5 and engine.unaccounted()["ubx"] == 0
    assert engine.counts["ubx_malformed"] + engine.counts["ubx_missing_field"] == 1
    assert engine.counts["ubx_non_finite"] == 1 and engine.bad_inputs == 2
