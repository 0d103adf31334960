from canspoofd.core.paper.detector import Evidence, PaperDetector, Verdict


def ev(distance_m: float) -> Evidence:
    return Evidence(time=0.0, distance_m=distance_m)


def test_paper_rule_needs_ten_in_a_row():
    det = PaperDetector(threshold_m=15.0, consecutive=10, clear_consecutive=10)
    verdicts = [det.update(ev(d)) for d in [20.0] * 9 + [5.0] + [20.0] * 9]
    assert Verdict.DETECTED not in verdicts and not det.latched
    assert det.update(ev(20.0)) is Verdict.DETECTED  # the 10th in a row since the reset
    assert det.latched


def test_exactly_at_threshold_is_not_over():
    det = PaperDetector(threshold_m=15.0, consecutive=1)
    assert det.update(ev(15.0)) is Verdict.TRUSTED
    assert det.update(ev(15.01)) is Verdict.DETECTED


def test_method_two_alarms_at_once_and_latches_until_cleared():
    det = PaperDetector(threshold_m=15.0, consecutive=1, clear_consecutive=3)
    assert det.update(ev(16.0)) is Verdict.DETECTED
    assert [det.update(ev(d)) for d in (3.0, 3.0, 40.0, 3.0, 3.0)] == [Verdict.SPOOFED] * 5
    assert det.update(ev(3.0)) is Verdict.CLEARED
    assert not det.latched and Verdict.CLEARED.trusted and not Verdict.SUSPECT.trusted


def test_a_can_outage_while_latched_ends_the_alarm_at_the_next_fix():
    """The track held its last CAN values through the silence: it says nothing of where the car
    is, so the next fix starts it again, whatever its distance."""
    det = PaperDetector(threshold_m=15.0, consecutive=1, clear_consecutive=10)
    assert det.update(ev(40.0)) is Verdict.DETECTED
    det.outage_s = 7.0
    assert det.update(ev(300.0)) is Verdict.CLEARED and not det.latched
    reason = det.clear_reason
    assert reason.cause == "reconstruction_lost" and reason.can_outage_s == 7.0
    assert reason.offset_m == 300.0 and reason.tests == ()
    assert det.outage_s is None and det.update(ev(40.0)) is Verdict.DETECTED


def test_an_outage_does_not_end_the_receivers_own_alarm_while_it_stands():
    det = PaperDetector(threshold_m=15.0, consecutive=1)
    det.latch("receiver", 3.0, 2.0)
    det.hold_until = 5.0
    det.outage_s = 7.0
    assert det.update(ev(3.0)) is Verdict.SPOOFED and det.latched
