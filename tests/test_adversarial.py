"""The adversarial tier: hostile receiver and CAN input must not switch detection off.

Each named case is one hostile input on a bundled drive (``vcan_fixtures``)
or a simulated one, run by ``fuzz_campaign.run_case``: the hostile input, then
a GPS jump (or drift) that must latch the detector, with every invariant
checked after every input (no exception, every input counted once, a finite
filter, strict-JSON events). The last tests run a seeded slice of the campaign
``make fuzz`` runs at length, and hypothesis over field values.
"""

from __future__ import annotations

import dataclasses
import math
import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_campaign as fc
from fuzz_campaign import Case, Hostile

# The repro: clean_urban, the hostile sentence at 60 s, the latitude +0.06' (111 m) from 120 s.
REPRO = Case(drive="clean_urban", start_s=55.0, hostile_at_s=60.0, attack_at_s=120.0, jump_m=111.0)
SHORT = dataclasses.replace(REPRO, attack_at_s=65.0)


def assert_caught(result: fc.CaseResult) -> None:
    messages = [f"[{f.invariant}] {f.detail.splitlines()[0][:300]}" for f in result.failures]
    assert not messages, "\n".join(
        messages + [f"input: {line!r}" for line in result.hostile_lines[:3]]
    )
    if not result.unaccounted_checked:
        pytest.skip("Engine.unaccounted() is not there yet: the books cannot be checked")


NOT_REJECTIONS = frozenset(
    {"can_unknown_id", "can_gaps", "can_outages", "nmea_no_fix", "nmea_sentences"}
)


def rejected(engine, prefix: str) -> int:
    """Inputs rejected for being wrong (not merely of no use: other IDs, no-fix epochs)."""
    return sum(
        n
        for key, n in engine.counts.items()
        if key.startswith(prefix) and key not in NOT_REJECTIONS
    )


def assert_one_rejected(result: fc.CaseResult, prefix: str, *, at_least: bool = False) -> None:
    assert result.engine is not None
    n = rejected(result.engine, prefix)
    counts = {k: v for k, v in result.engine.counts.items() if k.startswith(prefix)}
    assert n >= 1 if at_least else n == 1, f"{n} {prefix}* inputs rejected, not one: {counts}"


def run(case: Case, **hostile: str) -> fc.CaseResult:
    return fc.run_case(dataclasses.replace(case, hostile=Hostile(**hostile)) if hostile else case)


# -- non-finite numbers ---------------------------------------------------------------------------


@pytest.mark.parametrize("detector", ["consistency", "paper"])
def test_a_nan_course_at_60_s_leaves_the_111_m_jump_at_120_s_detected(detector):
    assert_caught(
        run(
            dataclasses.replace(REPRO, detector=detector),
            kind="rmc_field",
            target="course",
            value="nan",
        )
    )


@pytest.mark.parametrize(
    "kind,target,value",
    [
        ("rmc_field", "course", "inf"),
        ("rmc_field", "course", "1e999"),
        ("rmc_field", "speed", "nan"),
        ("gga_field", "hdop", "nan"),
        ("gga_field", "hdop", "inf"),
        ("gga_field", "hdop", "1e200"),
    ],
)
def test_one_non_finite_field_leaves_a_later_jump_detected(kind, target, value):
    assert_caught(run(SHORT, kind=kind, target=target, value=value))


# -- receiver cues narrow trust, never widen a gate ------------------------------------------------


@pytest.mark.parametrize("hdop,jump_m", [("20", 30.0), ("50", 111.0)])
def test_hdop_on_every_spoofed_fix_does_not_hide_the_jump(hdop, jump_m):
    case = dataclasses.replace(SHORT, hostile_at_s=SHORT.attack_at_s, jump_m=jump_m)
    assert_caught(run(case, kind="gga_field", target="hdop", value=hdop, persistence="persistent"))


@pytest.mark.parametrize(
    "target,value", [("satellites", "3"), ("satellites", "0"), ("quality", "6")]
)
@pytest.mark.parametrize("mode", ["replay", "live"])
def test_a_receiver_calling_every_spoofed_fix_poor_is_still_caught(target, value, mode):
    """Quality 6 (dead reckoning) or under 4 satellites on every jumped fix: tested, and accused."""
    case = dataclasses.replace(SHORT, hostile_at_s=SHORT.attack_at_s, mode=mode, jump_m=30.0)
    assert_caught(run(case, kind="gga_field", target=target, value=value, persistence="persistent"))


# -- time and date --------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["engine", "files"])
def test_one_rmc_dated_a_day_ahead_in_replay_costs_one_fix(path):
    result = run(dataclasses.replace(SHORT, path=path), kind="rmc_date", value="+1d")
    assert_caught(result)


@pytest.mark.parametrize(
    "stamp", ["(99999999999.0) vcan0 {id}#{data}", "(" + "9" * 400 + ") vcan0 {id}#{data}"]
)
def test_one_absurd_candump_stamp_costs_one_line(stamp):
    result = fc.run_case(
        dataclasses.replace(SHORT, hostile=Hostile("candump_line", stamp, target="speed")),
        keep_engine=True,
    )
    assert_one_rejected(result, "can_")
    assert_caught(result)


@pytest.mark.parametrize(
    "stamp", ["(99999999999.0) vcan0 {id}#{data}", "({t5:.6f}) vcan0 {id}#{data}"]
)
def test_a_burst_of_forged_candump_stamps_that_confirm_each_other_is_no_way_past(stamp):
    """Five speed frames stamped alike, between the steering frames: each costs its line, and the
    jump after them is caught (two in a row that confirm each other: test_engine's clock steps)."""
    case = dataclasses.replace(
        SHORT, hostile=Hostile("candump_line", stamp, "burst", target="speed")
    )
    result = fc.run_case(case, keep_engine=True)
    assert_caught(result)
    assert result.engine is not None and rejected(result.engine, "can_") <= fc.BURST_EPOCHS


@pytest.mark.parametrize("stamp_s", ["1e11", "+86400"])
def test_a_burst_of_forged_frame_stamps_straight_to_the_engine_is_no_way_past(stamp_s):
    result = fc.run_case(
        dataclasses.replace(SHORT, hostile=Hostile("can_stamp", stamp_s, "burst", target="speed")),
        keep_engine=True,
    )
    assert_caught(result)


@pytest.mark.parametrize("stamp_s", ["inf", "1e11", "+86400"])
def test_one_frame_stamped_in_the_far_future_costs_one_frame(stamp_s):
    """What a bus or a logger may stamp, straight to the engine: the car is still followed."""
    result = fc.run_case(
        dataclasses.replace(SHORT, hostile=Hostile("can_stamp", stamp_s, target="speed")),
        keep_engine=True,
    )
    assert_one_rejected(result, "can_")
    assert_caught(result)


PUSHES_S = [1.0, 5.0, 60.0, 3600.0, 86400.0, -1.0, -5.0, -3600.0, -86400.0]
FAST_PUSHES_S = {5.0, 86400.0, -5.0, -86400.0}  # the fast tier's: seconds and a day, either way


def pushes(values: list[float], fast: set[float]) -> list[object]:
    return [v if v in fast else pytest.param(v, marks=pytest.mark.slow) for v in values]


@pytest.mark.parametrize("shift_s", pushes(PUSHES_S, FAST_PUSHES_S))
@pytest.mark.parametrize("mode", ["replay", "live"])
def test_one_time_push_or_pull_leaves_a_later_jump_detected(shift_s, mode):
    assert_caught(
        run(dataclasses.replace(SHORT, mode=mode), kind="time_shift", value=repr(shift_s))
    )


@pytest.mark.parametrize("shift_s", pushes([2.0, 60.0, 86400.0, -5.0], {2.0, -5.0}))
@pytest.mark.parametrize("mode", ["replay", "live"])
def test_a_time_push_held_on_every_fix_is_no_way_past_the_detector(shift_s, mode):
    case = dataclasses.replace(SHORT, mode=mode, hostile_at_s=61.0)
    assert_caught(run(case, kind="time_shift", value=repr(shift_s), persistence="persistent"))


MIDNIGHT = 1767225600.0  # 2026-01-01T00:00:00Z


@pytest.fixture(scope="module")
def midnight_drive(tmp_path_factory):
    """An urban drive from 23:58:50 to 00:00:50 UTC."""
    return fc.simulated_drive(
        "midnight",
        tmp_path_factory.mktemp("midnight"),
        duration_s=120.0,
        seed=3,
        start_time=MIDNIGHT - 70.0,
    )


@pytest.mark.parametrize("mode", ["replay", "live"])
def test_a_drive_across_midnight_is_clean_then_catches_a_jump(midnight_drive, mode):
    case = Case(drive=midnight_drive, mode=mode, start_s=40.0, attack_at_s=100.0, jump_m=30.0)
    result = fc.run_case(case)
    assert min((a.time for a in result.alarms), default=math.inf) >= MIDNIGHT + 30.0, (
        "an alarm before the jump"
    )
    assert_caught(result)


def test_the_leap_second_23_59_60_is_no_alarm_and_no_way_past(midnight_drive):
    """Live, over a leap second: 23:59:60.0-.8, then every label a second behind the receive clock
    (which does not leap). Not spoofing: no alarm, and a jump 10 s later is still caught."""
    case = Case(
        drive=midnight_drive,
        mode="live",
        start_s=40.0,
        hostile_at_s=70.0,
        attack_at_s=80.0,
        jump_m=30.0,
        hostile=Hostile("leap_second", "23:59:60", "persistent"),
    )
    result = fc.run_case(case)
    assert any(",235960." in line for line in result.hostile_lines)
    assert any(",000000." in line for line in result.hostile_lines)  # a second after midnight
    assert min((a.time for a in result.alarms), default=math.inf) >= MIDNIGHT + 10.0 - 1e-6, (
        "an alarm before the jump"
    )
    assert_caught(result)


# -- fields a parser must refuse -------------------------------------------------------------------


@pytest.mark.parametrize(
    "target,value", [("ns", "X"), ("ns", "n"), ("ns", ""), ("ew", "Q"), ("ew", "N")]
)
def test_a_hemisphere_letter_other_than_nsew_is_refused(target, value):
    result = fc.run_case(
        dataclasses.replace(SHORT, hostile=Hostile("hemisphere", value, target=target)),
        keep_engine=True,
    )
    assert_one_rejected(result, "nmea_", at_least=True)
    assert_caught(result)


@pytest.mark.parametrize("minutes", ["4260.00000", "4299.99999"])
def test_latitude_minutes_of_60_or_more_are_refused(minutes):
    result = fc.run_case(
        dataclasses.replace(SHORT, hostile=Hostile("minutes", minutes, target="RMC")),
        keep_engine=True,
    )
    assert_one_rejected(result, "nmea_", at_least=True)
    assert_caught(result)


# -- a receiver that changes its rate -------------------------------------------------------------


RATES_HZ = {"1": (1.0,), "5": (5.0,), "10": (10.0,), "1-10": (1.0, 10.0)}


@pytest.fixture(scope="module")
def rate_drive(tmp_path_factory):
    """One 100 s drive per receiver rate, simulated when a test first asks for it."""
    directory = tmp_path_factory.mktemp("rates")
    drives: dict[str, str] = {}

    def get(label: str) -> str:
        if label not in drives:
            drives[label] = fc.simulated_drive(
                f"rate_{label}",
                directory,
                rates_hz=RATES_HZ[label],
                switch_s=7.0,
                duration_s=100.0,
                seed=1,
            )
        return drives[label]

    return get


@pytest.mark.parametrize(
    "label", [pytest.param(r, marks=pytest.mark.slow) for r in ("1", "5", "10")] + ["1-10"]
)
def test_a_1_mps_drift_is_detected_whatever_the_receiver_rate(rate_drive, label):
    """The position creeps north at 1 m/s while speed and course stay true. Every rate must meet
    the target, 15 s, and so must a receiver switching between 1 and 10 Hz: the fixes between the
    windows' one-a-second samples must not reset "in a row". At 5 Hz on this drive the filter
    follows the drift closely enough that the horizon test is the one."""
    case = Case(drive=rate_drive(label), start_s=40.0, attack_at_s=60.0, drift_mps=1.0, end_s=75.0)
    result = fc.run_case(case)
    t0 = fc.base_drive(case.drive).t0
    first = min((a.time for a in result.alarms), default=math.inf) - t0
    assert first >= 60.0, f"an alarm before the drift, at {first:.1f} s"
    assert_caught(result)


# -- the campaign ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_seeded_slice_of_the_campaign_finds_nothing(capsys):
    report = fc.run_campaign(seed=20261215, max_inputs=40_000)
    if report.failures:
        fc.print_report(report, shrink_failures=False)
    assert report.failures == 0, capsys.readouterr().out
    if not report.unaccounted_checked:
        pytest.skip("Engine.unaccounted() is not there yet: the books cannot be checked")


FIELD_TEXT = st.one_of(
    st.sampled_from(fc.FLOATS),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.text(alphabet=string.digits + ".-+eEnaifINF_ x", max_size=14),
)


@settings(
    max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    target=st.sampled_from(
        ["speed", "course", "hdop", "satellites", "quality", "altitude", "lat", "lon"]
    ),
    value=FIELD_TEXT,
    persistence=st.sampled_from(["once", "persistent"]),
)
def test_any_field_value_leaves_the_invariants_standing(target, value, persistence):
    kind = "rmc_field" if target in ("speed", "course", "lat", "lon") else "gga_field"
    if target in ("lat", "lon"):  # the position is the spoofer's anyway: once, then the jump
        persistence = "once"
    case = dataclasses.replace(
        SHORT,
        start_s=60.0,
        hostile_at_s=61.0,
        attack_at_s=63.0,
        hostile=Hostile(kind, value, persistence, target),
    )
    assert_caught(fc.run_case(case))


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    stamp=st.one_of(
        st.text(alphabet=string.digits, min_size=1, max_size=420),
        st.floats(min_value=0.0, allow_nan=False).map(
            lambda v: f"{v:.6f}" if math.isfinite(v) else "9" * 400
        ),
    )
)
def test_any_candump_stamp_costs_at_most_its_line(stamp):
    case = dataclasses.replace(
        SHORT,
        start_s=60.0,
        hostile_at_s=61.0,
        attack_at_s=63.0,
        hostile=Hostile("candump_line", f"({stamp}) vcan0 {{id}}#{{data}}", target="speed"),
    )
    assert_caught(fc.run_case(case))
