"""The replay's hot path gives what the plain path gives, to the last bit.

The bank's runs take their CAN inputs in batches (``DeadReckoner.follow``), unknown IDs are refused
without an exception, and the two logs are merged by their heads: each is checked here against the
one-at-a-time way it stands for.
"""

from __future__ import annotations

import heapq
import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import canspoofd.core.estimator.ekf as ekf
import canspoofd.sources.logs as logs
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.core.estimator.ekf import (
    SPEED_INPUT,
    STEERING_INPUT,
    DeadReckoner,
    initial_covariance,
    initial_state,
)
from canspoofd.core.kinematics import KinematicModel
from canspoofd.data import find_fixture
from canspoofd.errors import FrameRejected
from canspoofd.model.profile import EstimatorConfig, load_profile
from canspoofd.offline.replay import _merged, replay
from canspoofd.sources.logs import (
    BadLine,
    FrameRecord,
    Keep,
    SentenceRecord,
    SetAside,
    _checked_clock,
    _Clock,
    _numbered_lines,
)
from conftest import FIXTURES, PROFILES

CFG = EstimatorConfig()
MODEL = KinematicModel(wheelbase_m=2.7, steering_ratio=12.4)


def _reckoner() -> DeadReckoner:
    state = initial_state(3.0, -2.0, 0.4)
    state[ekf.K], state[ekf.G], state[ekf.B] = 1.02, 0.97, 0.01
    return DeadReckoner(MODEL, CFG, state, initial_covariance(CFG, math.radians(2.0)), 0.0)


def _inputs(n: int) -> list[tuple[float, int, float, float]]:
    """Speed at 50 Hz and steering at 100 Hz on one clock, with a repeated stamp and a pause."""
    rng = np.random.default_rng(7)
    out = []
    t = 0.0
    for i in range(n):
        t += 0.0 if i == 40 else (0.7 if i == 300 else 0.01)
        if i % 3 == 0:
            out.append((t, SPEED_INPUT, 12.0 + float(rng.normal(0.0, 0.5)), 0.0))
        else:
            sigma = 0.002 if i > 200 else 0.0
            out.append((t, STEERING_INPUT, float(rng.normal(0.0, 0.3)), sigma))
    return out


def _fingerprint(run: DeadReckoner) -> tuple:
    return (
        run.s.tolist(),
        run.P.tolist(),
        run.time,
        run.v_raw,
        run.accel_mps2,
        run.delta,
        run.speed_interval_s,
        run.steer_interval_s,
        list(run._sx),
        list(run._sy),
        list(run._st),
        run._q_heading,
        run._q_along,
        run._q_slip,
        run._elapsed,
        run.resolution_sigma_rad,
    )


def test_a_batch_of_inputs_leaves_a_run_exactly_as_the_inputs_one_at_a_time():
    inputs = _inputs(600)  # 6 s: many covariance flushes, a repeated stamp and a 0.7 s pause
    one_by_one, batched = _reckoner(), _reckoner()
    for time, kind, value, sigma in inputs:
        if kind == SPEED_INPUT:
            one_by_one.set_speed(time, value)
        else:
            one_by_one.resolution_sigma_rad = sigma
            one_by_one.set_steering(time, value)
    batched.follow(inputs[:250])
    batched.follow(inputs[250:])
    assert _fingerprint(batched) == _fingerprint(one_by_one)
    assert one_by_one.s[ekf.X] != 3.0  # it moved


# Two replays each: the attack in the slow tier, the clean drive in both.
@pytest.mark.parametrize(
    "name", [pytest.param("attack_drift", marks=pytest.mark.slow), "clean_urban"]
)
def test_the_deferred_bank_gives_the_events_of_a_bank_stepped_on_every_sample(name, monkeypatch):
    fixture = find_fixture(name, FIXTURES)
    profile = load_profile(fixture.profile_path)

    def events() -> list[str]:
        engine = Engine(profile=profile, decoder=FrameDecoder(profile), detector_name="consistency")
        return [e.to_json() for e in replay(engine, fixture.can_log, fixture.nmea)]

    deferred = events()
    monkeypatch.setattr(ekf, "BANK_BACKLOG", 1)  # every input taken by every run at once
    stepped = events()
    assert deferred == stepped
    assert any('"spoofing_detected"' in line for line in deferred) == (name == "attack_drift")


@pytest.mark.parametrize(
    "name", [pytest.param("attack_turn", marks=pytest.mark.slow), "clean_highway"]
)
def test_runs_past_the_heading_cap_are_dropped_and_fewer_step(name):
    """A run whose heading is past BANK_MAX_HEADING_SIGMA_RAD is dropped, and fewer runs step.
    On these drives none would have come back under it, so the events are those of a bank that
    keeps every run to the end of its age (the noise estimate's)."""
    fixture = find_fixture(name, FIXTURES)
    profile = load_profile(fixture.profile_path)

    def run(keep: bool) -> tuple[list[str], int]:
        runs = 0

        def count(_a: object, _v: object) -> None:
            nonlocal runs
            runs += len(engine.pipeline.estimator._bank)  # type: ignore[attr-defined]

        engine = Engine(
            profile=profile,
            decoder=FrameDecoder(profile),
            detector_name="consistency",
            on_assessment=count,
            keep_untested_runs=keep,
        )
        return [e.to_json() for e in replay(engine, fixture.can_log, fixture.nmea)], runs

    (kept, kept_runs), (dropped, dropped_runs) = run(True), run(False)
    assert dropped == kept
    assert dropped_runs < kept_runs


def test_the_bank_holds_a_bounded_backlog_while_no_fix_comes():
    fixture = find_fixture("clean_urban", FIXTURES)
    profile = load_profile(fixture.profile_path)
    engine = Engine(profile=profile, decoder=FrameDecoder(profile), detector_name="consistency")
    list(replay(engine, fixture.can_log, fixture.nmea))
    estimator = engine.pipeline.estimator  # type: ignore[attr-defined]
    assert estimator.bank  # runs exist at the drive's end
    t = estimator.filter.time
    for i in range(1, 3 * ekf.BANK_BACKLOG):
        estimator.feed_speed(t + i * 0.01, 10.0)
        assert len(estimator._backlog) < ekf.BANK_BACKLOG
    assert all(run.time == estimator.filter.time for run in estimator.bank)


def test_an_unknown_id_is_refused_with_the_detail_decode_gives():
    profile = load_profile(PROFILES / "demo.toml")
    decoder = FrameDecoder(profile)
    seen: list[tuple[str, str, str, int]] = []
    engine = Engine(profile=profile, decoder=decoder, on_reject=lambda *a: seen.append(a))
    for extended in (False, True):
        with pytest.raises(FrameRejected) as refused:
            decoder.decode(0x7FF, b"\x00" * 8, 1.0, is_extended=extended)
        engine.feed_frame(0x7FF, b"\x00" * 8, 1.0, is_extended=extended)
        assert seen[-1][:3] == ("can", "unknown_id", str(refused.value))
    assert not decoder.knows(0x7FF)
    # A non-finite stamp is time_invalid before it is an unknown ID, as decode says.
    engine.feed_frame(0x7FF, b"\x00" * 8, math.nan)
    assert seen[-1][1] == "time_invalid"
    assert engine.counts["can_unknown_id"] == 2 and engine.counts["frames"] == 3
    assert not any(engine.unaccounted().values())


_times = st.one_of(st.none(), st.floats(0.0, 10.0).map(lambda t: round(t, 1)))


@given(
    st.lists(_times, max_size=30),
    st.lists(st.floats(0.0, 10.0).map(lambda t: round(t, 1)), max_size=30),
    st.sampled_from([0.0, 0.5, -1.0]),
)
def test_the_two_logs_merge_in_heapq_merges_order(frame_times, sentence_times, offset_s):
    # Neither stream need be sorted (hostile stamps): the order is still heapq.merge's.
    frames = [
        FrameRecord(t, i, b"") if t is not None else BadLine(None, "can", i, "x")
        for i, t in enumerate(frame_times)
    ]
    sentences = [SentenceRecord(t, f"${i}") for i, t in enumerate(sentence_times)]
    expected = [
        (time, record)
        for time, _, record in heapq.merge(
            ((r.time if r.time is not None else -math.inf, 0, r) for r in frames),
            ((r.time - offset_s, 1, r) for r in sentences),
            key=lambda item: (item[0], item[1]),
        )
    ]
    assert list(_merged(frames, sentences, offset_s)) == expected


# candump lines of every kind the reader judges: frames the profile keeps (0x100) and refuses
# (0x200, 29-bit 0x100), error frames, remote frames, malformed lines, and stamps that step back,
# jump (confirmed or not) or are negative.
_KEPT = {(0x100, False)}
_line = st.tuples(
    st.sampled_from(
        ["100#0011", "200#0011", "00000100#00", "200#R", "20000004#0004000000000000", "200#001"]
    ),
    st.sampled_from([0.0, 0.0, 0.0, 0.01, 0.3, 0.6, 2.0, -0.2, -5.0]),
)


@given(st.lists(_line, max_size=40), st.booleans())
def test_frames_set_aside_are_the_frames_refused_one_by_one(lines, garbage_first):
    text, time = [], 100.0
    if garbage_first:
        text.append("not a frame")
    for body, step in lines:
        time = round(time + step, 6)
        text.append(f"({time:.6f}) can0 {body}")

    def keep(frame_id: int, extended: bool) -> bool:
        return (frame_id, extended) in _KEPT

    def refused(record: object) -> bool:
        return (
            isinstance(record, FrameRecord)
            and not record.is_error_frame
            and not keep(record.frame_id, record.is_extended)
        )

    plain = read_candump_lines(text, None)
    fast = read_candump_lines(text, keep)
    # Each refused frame one by one, or inside a SetAside: the same sequence otherwise.
    expected = ["refused" if refused(r) else r for r in plain]
    got: list[object] = []
    for r in fast:
        if isinstance(r, SetAside):
            assert r.count > 0
            first = len(got)
            got.extend(["refused"] * r.count)
            assert r.time == plain[first].time  # type: ignore[union-attr]
        else:
            got.append("refused" if refused(r) else r)
    assert got == expected
    assert not any(
        isinstance(a, SetAside) and isinstance(b, SetAside) for a, b in itertools.pairwise(fast)
    )


def test_a_log_of_more_ids_than_the_reader_remembers_is_read_the_same(monkeypatch):
    """The line reader remembers whether an ID is refused for REFUSED_IDS_KEPT IDs, and forgets
    them all past it (a hostile log may carry every 29-bit ID): the records are the same."""
    text = [f"({100.0 + i * 0.001:.6f}) can0 {0x200 + i % 7:03X}#0011" for i in range(50)]
    text.insert(20, "(100.020500) can0 100#0011")  # one the profile keeps, between them

    def keep(frame_id: int, extended: bool) -> bool:
        return (frame_id, extended) in _KEPT

    remembered = read_candump_lines(text, keep)
    monkeypatch.setattr(logs, "REFUSED_IDS_KEPT", 3)
    forgetting = read_candump_lines(text, keep)
    assert forgetting == remembered
    assert sum(r.count for r in forgetting if isinstance(r, SetAside)) >= 45


def read_candump_lines(lines: list[str], keep: Keep | None) -> list[object]:
    """What read_candump makes of these lines, from memory: the line reader counts the refused
    frames on the clock's common path into the clock's books, as read_candump has it."""
    clock = _Clock()
    return list(_checked_clock(_numbered_lines(lines, keep, clock), keep, clock))


def test_unknown_frames_at_once_are_counted_as_one_at_a_time():
    profile = load_profile(PROFILES / "demo.toml")
    seen: list[tuple[str, str, str, int]] = []
    one = Engine(profile=profile, decoder=FrameDecoder(profile))
    hooked = Engine(
        profile=profile, decoder=FrameDecoder(profile), on_reject=lambda *a: seen.append(a)
    )
    each = Engine(profile=profile, decoder=FrameDecoder(profile))
    one.feed_unknown_frames(5, "unknown_id: 0x7FF")
    hooked.feed_unknown_frames(5, "unknown_id: 0x7FF")
    for _ in range(5):
        each.feed_frame(0x7FF, b"\x00" * 8, 1.0)
    assert one.counts == hooked.counts == each.counts
    assert [count for *_, count in seen] == [1, 2, 3, 4, 5]
    assert not any(one.unaccounted().values())
