"""The integrity state machine: escalation at once, calm only after it held, one event a change."""

from __future__ import annotations

import pytest

from canspoofd.core.integrity import HOLD_S, MAVLINK, Condition, IntegrityMonitor
from canspoofd.model.events import IntegrityState

OK = Condition("OK", "consistent")
SUSPECT = Condition("SUSPECT", "fix_failed_test")
DETECTED = Condition("DETECTED", "spoofing_detected")
MITIGATED = Condition("MITIGATED", "spoofing_detected")
LOST = Condition("UNKNOWN", "gps_lost")


def run(conditions: list[tuple[float, Condition]]) -> list[IntegrityState]:
    monitor = IntegrityMonitor()
    events = [monitor.observe(t, c) for t, c in conditions]
    return [e for e in events if e is not None]


def states(events: list[IntegrityState]) -> list[tuple[float, str]]:
    return [(round(e.time, 6), e.state) for e in events]


def test_it_starts_unknown_and_takes_ok_once_it_has_held():
    events = run([(0.0, OK), (0.5, OK), (1.0, OK), (5.0, OK)])
    assert states(events) == [(1.0, "OK")]
    assert events[0].previous == "UNKNOWN"
    assert events[0].mavlink == 1


def test_a_worse_condition_is_taken_at_once():
    events = run([(0.0, OK), (1.0, OK), (2.0, SUSPECT), (2.1, MITIGATED)])
    assert states(events) == [(1.0, "OK"), (2.0, "SUSPECT"), (2.1, "MITIGATED")]
    assert [e.mavlink for e in events] == [1, 1, 2]


def test_one_failed_fix_at_1_hz_returns_to_ok_after_the_hold():
    seq = [(float(t), OK) for t in range(5)] + [(5.0, SUSPECT)]
    seq += [(float(t), OK) for t in range(6, 10)]
    assert states(run(seq)) == [(1.0, "OK"), (5.0, "SUSPECT"), (7.0, "OK")]


@pytest.mark.parametrize("rate_hz", [1.0, 5.0, 10.0])
def test_alternating_pass_and_fail_does_not_flap(rate_hz):
    seq = [(k / rate_hz, SUSPECT if k % 2 else OK) for k in range(int(60 * rate_hz))]
    # The first fix is OK but does not hold; the next is SUSPECT, and every OK after it meets a
    # SUSPECT again within 1 / rate_hz <= HOLD_S: it never calms.
    assert 1.0 / rate_hz <= HOLD_S
    assert states(run(seq)) == [(round(1 / rate_hz, 6), "SUSPECT")]


def test_a_clear_gives_way_at_once_but_detected_to_mitigated_waits():
    seq = [(0.0, OK), (1.0, OK), (2.0, DETECTED), (2.5, MITIGATED), (3.0, MITIGATED)]
    seq += [(3.6, MITIGATED), (4.0, OK)]
    events = run(seq)
    assert states(events) == [(1.0, "OK"), (2.0, "DETECTED"), (3.6, "MITIGATED"), (4.0, "OK")]
    assert events[-1].previous == "MITIGATED"


def test_a_calm_stretch_takes_the_worst_state_it_saw():
    # From SUSPECT, GPS is lost (UNKNOWN) and then fixes pass: the stretch held 1 s, and the
    # state it takes is the worst of it, UNKNOWN, not OK.
    seq = [(0.0, SUSPECT), (0.2, OK), (0.6, LOST), (1.2, OK)]
    events = run(seq)
    assert states(events) == [(0.0, "SUSPECT"), (1.2, "UNKNOWN")]
    assert events[-1].reason == "gps_lost"


def test_the_condition_of_the_state_itself_restarts_the_hold():
    seq = [(0.0, SUSPECT), (0.5, OK), (1.0, SUSPECT), (1.5, OK), (2.4, OK), (2.5, OK)]
    assert states(run(seq)) == [(0.0, "SUSPECT"), (2.5, "OK")]


def test_mavlink_values_follow_gps_spoofing_state():
    assert MAVLINK == {"UNKNOWN": 0, "OK": 1, "SUSPECT": 1, "MITIGATED": 2, "DETECTED": 3}
