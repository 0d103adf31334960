"""The cross-drive evaluation: commissioned on one drive, tested on the car's others.

The fast tests count constructed events and rows; the slow ones run it on two short simulated
drives of one slightly wrong car (one with a GPS glitch cut in, a false alarm whose answer is
known) and on two cut IDF drives (../shared/data, skipped when absent).
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from canspoofd import data
from canspoofd.evaluation import cross_drive as cd
from canspoofd.evaluation.matrix import decoded
from canspoofd.model.events import LatLon, SpoofingCleared, SpoofingDetected
from canspoofd.model.geo import LocalFrame
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import GpsFix, SpeedSample
from canspoofd.offline.replay import Drive
from canspoofd.sim.attacks import jump_fixes
from canspoofd.sim.simulate import AttackSpec, SimConfig, simulate
from conftest import IDF, require_shared_data

# -- fast: what is counted ----------------------------------------------------------------------


def test_alarms_pair_each_alarm_with_the_fix_that_trusted_gps_again():
    at = LatLon(0.0, 0.0)
    events = [
        SpoofingDetected(time=10.0, gps=at),
        SpoofingCleared(time=25.0, gps=at),
        SpoofingDetected(time=40.0, gps=at),
        SpoofingDetected(time=90.0, gps=at),  # after the end asked for
    ]
    spans = cd.alarms(events, end=60.0)
    assert spans == [(10.0, 25.0), (40.0, None)]
    assert cd._in_alarm_at(spans, 30.0) is False and cd._in_alarm_at(spans, 50.0) is True


def _straight_drive(stopped_until_s: float, gap: tuple[float, float] | None = None) -> Drive:
    """1 Hz fixes and 10 Hz speed for 1200 s: standing still, then 10 m/s; optionally a logger
    gap (no fix) from gap[0] for gap[1] s."""
    frame = LocalFrame(51.6, 5.4)
    t0 = 1.6e9
    fixes, samples = [], []
    for k in range(1200):
        x = max(k - stopped_until_s, 0.0) * 10.0
        if gap is None or not gap[0] <= k < gap[0] + gap[1]:
            fixes.append(GpsFix(t0 + k, *frame.to_latlon(x, 0.0)))
        for j in range(10):
            t = k + j / 10
            samples.append(SpeedSample(t0 + t, 0.0 if t < stopped_until_s else 10.0))
    return Drive(list(samples), fixes, len(samples), {})


def test_onsets_wait_for_the_car_to_move_and_skip_logger_gaps(demo_profile):
    settings = cd.Settings(every_s=300.0, lead_s=150.0, after_s=60.0)
    drive = _straight_drive(stopped_until_s=400.0, gap=(780.0, 5.0))
    t0 = drive.fixes[0].time
    got = [round(t - t0) for t in cd.onsets(drive, demo_profile, settings)]
    # Stretches from 150, 450, 750, 1050: the first waits for the car (400 s); the third for the
    # gap at 780-785 s to be more than 10 s behind (the onset's fixes from 10 s before it to 30 s
    # after, and the fix on either side, at most 2 s apart).
    assert got == [400, 450, 800, 1050]
    fewer = cd.onsets(drive, demo_profile, dataclasses.replace(settings, max_onsets=2))
    assert [round(t - t0) for t in fewer] == [400, 450]


def _stalled_drive(slowed: bool, fixes_go_on: bool = False) -> Drive:
    """10 m/s for 100 s, both logs silent from 50 s for 7 s; before it the recorded fixes slow to
    1 m/s for 3 s (``slowed``), and with ``fixes_go_on`` the fixes carry on through the gap."""
    frame = LocalFrame(51.6, 5.4)
    t0, x = 1.6e9, 0.0
    fixes, samples = [], []
    for k in range(100):
        in_gap = 50 < k < 57
        x += 1.0 if slowed and 47 < k <= 50 else 10.0
        if not in_gap or fixes_go_on:
            fixes.append(GpsFix(t0 + k, *frame.to_latlon(x, 0.0)))
        if not in_gap:
            samples += [
                SpeedSample(t0 + k + j / 10, 10.0)
                for j in range(10)
                if k + j / 10 <= 50.0 or k >= 57
            ]
    return Drive(samples, fixes, len(samples), {})


def test_a_logger_stall_is_both_logs_silent_after_the_fixes_slowed():
    t0 = 1.6e9
    assert cd.logger_stalls(_stalled_drive(slowed=True), 1.0) == [t0 + 50.0]
    # The fixes kept pace with the wheels: a gap, not the logger's GPS disagreeing with the car.
    assert cd.logger_stalls(_stalled_drive(slowed=False), 1.0) == []
    # CAN fell silent but the fixes went on: a CAN outage.
    assert cd.logger_stalls(_stalled_drive(slowed=True, fixes_go_on=True), 1.0) == []
    assert cd._at_stall(t0 + 50.5, [t0 + 50.0]) and not cd._at_stall(t0 + 45.0, [t0 + 50.0])


def _row(cls, **kw):
    common = {"car": "c", "drive": "a", "profile": "commissioned", "commissioned_on": "a"}
    return cls(**{**common, **kw})


def test_summary_counts_false_alarms_and_detections_in_and_out_of_sample(demo_profile):
    report = cd.CarReport("c", demo_profile, [("a", 1.0), ("b", 2.0)])
    report.clean += [
        _row(
            cd.CleanRow,
            sample="in",
            detector="paper",
            hours=1.0,
            false_alarms=0,
            alarm_s=0.0,
            longest_alarm_s=None,
            trusted_again_s=(),
        ),
        _row(
            cd.CleanRow,
            drive="b",
            sample="out",
            detector="paper",
            hours=2.0,
            false_alarms=2,
            alarm_s=100.0,
            longest_alarm_s=80.0,
            trusted_again_s=(20.0, None),
        ),
    ]
    report.attacks += [
        _row(
            cd.AttackRow,
            sample="out",
            detector="paper",
            attack="jump",
            onset_s=200.0,
            outcome=outcome,
            delay_s=delay,
        )
        for outcome, delay in (
            ("detected", 1.0),
            ("detected", 4.0),
            ("missed", None),
            ("in_alarm", None),
        )
    ]
    report.fallback += [
        _row(
            cd.FallbackRow,
            sample="out",
            detector="paper",
            onset_s=200.0,
            error_m=e,
            mean_speed_mps=8.0,
            urban=True,
            in_alarm_at_onset=False,
            lag_s=0.0,
        )
        for e in (5.0, 12.0)
    ]
    inn, out = cd.summarise(report)
    assert (inn["sample"], inn["hours"], inn["false_alarms"], inn["per_hour"]) == ("in", 1.0, 0, 0)
    assert (out["false_alarms"], out["per_hour"], out["alarm_s"]) == (2, 1.0, 100.0)
    assert (out["trusted_again_max_s"], out["never_trusted_again"]) == (20.0, 1)
    jump = out["jump"]
    assert (jump["cases"], jump["detected"], jump["missed"], jump["in_alarm"]) == (4, 2, 1, 1)
    assert (jump["median_delay_s"], jump["max_delay_s"]) == (2.5, 4.0)
    assert out["fallback"]["urban_max_m"] == 12.0 and out["fallback"]["urban_mean_m"] == 8.5
    met = {t["target"]: t["met"] for t in cd.targets([inn, out])}
    assert met["0 false alarms in >= 5 h"] is False
    assert met["jump within 3 s"] is False  # one missed, one at 4 s
    assert met["trusted again within 60 s after a false alarm"] is False  # one never
    assert met["fallback after a 30 s dropout <= 15 m (urban)"] is True


# -- slow: two simulated drives of one car ------------------------------------------------------

GLITCH_S = (150.0, 10.0)  # on the second drive, GPS 100 m off for 10 s: a known false alarm
# The glitch's drive commissions too, every fix trusted: its 100 m would be the noise estimate's
# to explain (as any drive's glitches are: commissioning assumes GPS is good). These tests are of
# the rotations; the IDF test below commissions with the noise figures.
SIM_SETTINGS = cd.Settings(every_s=60.0, lead_s=60.0, after_s=30.0, max_onsets=1, noise=False)


@pytest.fixture(scope="module")
def sim_car():
    profile = load_profile(data.profile_path())
    drives = []
    for seed in (1, 2):
        config = SimConfig(
            scenario="urban",
            duration_s=200.0,
            seed=seed,
            gps_rate_hz=1.0,
            true_steering_ratio=profile.steering_ratio * 1.04,
            true_steering_offset_deg=1.0,
            speed_scale_error=0.01,
            attack=AttackSpec("none"),
        )
        drive = decoded(simulate(config, profile), profile)
        if seed == 2:
            start = drive.fixes[0].time + GLITCH_S[0]
            glitch = jump_fixes(drive.fixes, start, jump_m=100.0, end=start + GLITCH_S[1])
            drive = Drive(drive.samples, glitch, drive.frames, drive.rejected)
        drives.append(cd.CarDrive(f"seed{seed}", drive))
    return cd.Car("simulated", profile, tuple(drives))


@pytest.fixture(scope="module")
def sim_report(sim_car):
    (report,) = cd.cross_drive([sim_car], SIM_SETTINGS, workers=2)
    return report


@pytest.mark.slow
def test_a_drive_commissions_by_calibrate_when_asked(sim_car):
    """`--commission-with calibrate`: the profile `canspoofd calibrate` writes, the car's ratio
    (4 % over the spec sheet's) measured and claimed, and the report says how it was made."""
    settings = dataclasses.replace(SIM_SETTINGS, commissioning="calibrate")
    learned = cd.run_job(cd.Job("commission", 0, 0), [sim_car], SIM_SETTINGS)
    calibrated = cd.run_job(cd.Job("commission", 0, 0), [sim_car], settings)
    assert isinstance(calibrated, type(sim_car.profile)) and calibrated != learned
    truth = sim_car.profile.steering_ratio * 1.04
    assert calibrated.steering_ratio == pytest.approx(truth, rel=0.03)
    assert "steering_ratio" in calibrated.calibrated
    report = cd.CarReport(sim_car.name, sim_car.profile, [])
    text = cd.markdown_report([report], command="x", settings=settings, left_out=[])
    assert "`canspoofd calibrate`" in text and "online learner" not in text


@pytest.mark.slow
def test_every_drive_is_in_sample_once_and_out_of_sample_for_the_others(sim_report):
    summary = {(r["profile"], r["detector"], r["sample"]): r for r in cd.summarise(sim_report)}
    hours = sum(h for _, h in sim_report.drives)
    for detector in ("consistency", "paper"):
        assert ("spec", detector, "in") not in summary  # the spec sheet was tuned on no drive
        assert summary[("spec", detector, "out")]["hours"] == pytest.approx(hours, abs=1e-3)
        # Two drives: each commissions once (in sample) and is tested by the other's profile.
        for sample in ("in", "out"):
            row = summary[("commissioned", detector, sample)]
            assert row["drives"] == 2 and row["hours"] == pytest.approx(hours, abs=1e-3)
    for row in sim_report.clean:
        assert (row.sample == "in") == (row.commissioned_on == row.drive)
    assert [c.drive for c in sim_report.commissioned] == ["seed1", "seed2"]
    for c in sim_report.commissioned:  # the car's ratio is 4 % over the profile's 12.4
        assert c.steering_ratio != 12.4 and "steering_ratio" in c.calibrated


@pytest.mark.slow
def test_the_glitch_is_the_one_false_alarm_and_gps_is_trusted_again(sim_report):
    for row in sim_report.clean:
        if row.drive == "seed1":
            assert row.false_alarms == 0, row
            continue
        assert row.false_alarms == 1, row
        (again,) = row.trusted_again_s
        # The glitch starts 150 s in, the drive ends at 200 s: an alarm not cleared lasts to it.
        assert row.alarm_s == row.longest_alarm_s
        if again is None:
            assert 39.0 <= row.alarm_s <= 50.0, row
        else:
            assert row.alarm_s == again and again >= 10.0, row
        if row.detector == "consistency":
            # GPS back on the truth is trusted again (design: latch, no snap-back).
            assert again is not None, row


@pytest.mark.slow
def test_a_30_m_jump_takes_the_paper_rule_ten_fixes(sim_report):
    jumps = [a for a in sim_report.attacks if a.attack == "jump"]
    assert len(jumps) == 2 * 2 * 3  # drives x detectors x profiles, one onset each
    for a in jumps:
        assert a.outcome == "detected", a
        assert a.delay_s is not None
        if a.detector == "paper":
            assert a.delay_s == pytest.approx(9.0, abs=0.05)  # the tenth fix at 1 Hz
        else:
            assert a.delay_s <= 3.0
    assert {a.attack for a in sim_report.attacks} == set(cd.ATTACK_NAMES)


@pytest.mark.slow
def test_report_has_both_columns_and_the_targets(sim_report):
    text = cd.markdown_report(
        [sim_report],
        command="canspoofd evaluate --cross-drive",
        settings=SIM_SETTINGS,
        left_out=["rav4: one drive"],
    )
    assert "in sample | out of sample" in text and "the same drives reused" in text
    assert "| commissioned | paper | jump |" in text and "Against the targets" in text
    assert "- rav4: one drive" in text
    body = cd.report_json([sim_report], command="x", settings=SIM_SETTINGS, left_out=[])
    parsed = json.loads(json.dumps(body))
    assert parsed["cars"][0]["car"] == "simulated" and parsed["cars"][0]["targets"]
    for fb in sim_report.fallback:
        assert fb.error_m is not None and math.isfinite(fb.error_m)


# -- slow: the real IDF drives ------------------------------------------------------------------


@pytest.mark.slow
def test_idf_commissioned_on_one_drive_and_tested_on_another():
    require_shared_data()
    if not IDF.is_dir():
        pytest.skip(f"the IDF drives are not at {IDF}")
    car = cd.load_car(IDF)
    # Each drive has one of its logger's gaps after its fixes slowed to a crawl at motorway speed
    # (at 1544, 667 and 821 s), and two where they did not.
    assert [
        [round(t - d.drive.fixes[0].time) for t in cd.logger_stalls(d.drive, 1.0)]
        for d in car.drives
    ] == [[1544], [667], [821]]
    # Two drives, ten minutes each: one rotation each way, one onset per attack.
    cut = tuple(
        cd.CarDrive(d.name, cd.window(d.drive, d.drive.fixes[0].time, d.drive.fixes[0].time + 600))
        for d in car.drives[:2]
    )
    settings = cd.Settings(max_onsets=1)
    (report,) = cd.cross_drive([cd.Car(car.name, car.profile, cut)], settings, workers=2)
    for c in report.commissioned:  # within the learner's bounds around the spec's 15.0
        assert 7.5 <= c.steering_ratio <= 30.0 and c.steering_ratio != 15.0
        # The logger's stamps stray by hundredths of a second, and step by a quarter.
        assert 0.02 <= c.gps_time_sigma_s <= 0.15
    summary = cd.summarise(report)
    assert {(r["profile"], r["sample"]) for r in summary} == {
        ("spec", "out"),
        ("commissioned", "in"),
        ("commissioned", "out"),
    }
    for row in summary:
        assert row["hours"] == pytest.approx(2 * 600 / 3600, abs=0.01)
        for attack in cd.ATTACK_NAMES[:-1]:
            cell = row[attack]
            assert cell["cases"] == 2 and cell["detected"] + cell["missed"] + cell["in_alarm"] == 2
