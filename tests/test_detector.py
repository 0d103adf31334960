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
