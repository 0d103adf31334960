"""Receivers that report position only (no speed, no course) at 1-20 Hz, receivers whose fixes
repeat between position updates, and logger gaps: simulated drives replayed through the Engine,
the repeat filter on its own, and the real IDF drives (position only, 1 Hz, gaps of 7-8 s)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import pytest

from canspoofd.cli import main
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.core.repeats import MAX_REPEAT_WINDOW_S, RepeatFilter
from canspoofd.model.events import Event, GpsLost, GpsRestored, SpoofingDetected, Summary
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.model.samples import GpsFix
from canspoofd.offline.replay import replay
from canspoofd.sim.simulate import AttackSpec, LoggerGap, SimConfig, simulate, write_drive
from canspoofd.sources.logs import read_nmea_file
from conftest import IDF, PROFILES, require_shared_data

DEMO = PROFILES / "demo.toml"
DURATION_S = 120.0
ATTACK_AT_S = 60.0
# The targets for an attack at once (docs/design.md: reading the results): a jump or a freeze
# within 3 s of its onset.
DETECT_WITHIN_S = 3.0


def position_only(course: str = "none") -> VehicleProfile:
    """The demo car with a receiver that gives no speed, and a course of ``course``."""
    base = load_profile(DEMO)
    estimator = dataclasses.replace(base.estimator, gps_speed="none", gps_course=course)
    return dataclasses.replace(base, estimator=estimator)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A position-only drive per configuration, simulated when a test first asks for it."""
    directory = tmp_path_factory.mktemp("position_only")
    drives: dict[SimConfig, Path] = {}

    def get(cfg: SimConfig) -> Path:
        if cfg not in drives:
            prefix = directory / f"drive{len(drives)}"
            write_drive(
                simulate(cfg, load_profile(DEMO)), prefix, command=["test"], profile_path=str(DEMO)
            )
            drives[cfg] = prefix
        return drives[cfg]

    return get


def config(
    scenario: str,
    rate_hz: float,
    *,
    update_hz: float | None = None,
    attack: AttackSpec | None = None,
    gaps: tuple[LoggerGap, ...] = (),
    seed: int = 1,
) -> SimConfig:
    return SimConfig(
        scenario=scenario,  # type: ignore[arg-type]
        duration_s=DURATION_S,
        seed=seed,
        gps_rate_hz=rate_hz,
        gps_update_hz=update_hz,
        gps_position_only=True,
        logger_gaps=gaps,
        attack=attack or AttackSpec(),
    )


def run(
    prefix: Path,
    detector: str = "consistency",
    course: str = "none",
    *,
    record_trace: bool = False,
) -> tuple[list[Event], Engine]:
    profile = position_only(course)
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        detector_name=detector,  # type: ignore[arg-type]
        record_trace=record_trace,
    )
    events = list(replay(engine, f"{prefix}.log", f"{prefix}.nmea"))
    assert not any(engine.unaccounted().values())
    return events, engine


def alarms(events: list[Event], cfg: SimConfig) -> list[float]:
    """When each alarm was raised, in seconds from the drive start."""
    return [e.time - cfg.start_time for e in events if isinstance(e, SpoofingDetected)]


def summary(events: list[Event]) -> dict[str, int]:
    last = events[-1]
    assert isinstance(last, Summary)
    return last.counts


def assert_caught(events: list[Event], cfg: SimConfig) -> None:
    times = alarms(events, cfg)
    assert times, "the attack was not detected"
    assert times[0] >= ATTACK_AT_S, f"an alarm before the attack, at {times[0]:.1f} s"
    delay_s = times[0] - ATTACK_AT_S
    assert delay_s <= DETECT_WITHIN_S, f"detected {delay_s:.1f} s after the onset"


def slow_unless(fast: set[tuple[object, ...]], *cases: tuple[object, ...]) -> list[object]:
    return [pytest.param(*c, marks=() if c in fast else pytest.mark.slow) for c in cases]


# -- the repeat filter ----------------------------------------------------------------------------


def fix(time: float, lat_deg: float) -> GpsFix:
    return GpsFix(time=time, lat_deg=lat_deg, lon_deg=5.0)


def feed_receiver(
    repeats: RepeatFilter,
    seconds: float,
    *,
    output_hz: float,
    update_hz: float,
    start_s: float = 0.0,
    trusted: bool = True,
) -> list[float | None]:
    """A receiver printing ``output_hz`` epochs of a position computed at ``update_hz``."""
    out = []
    for k in range(round(seconds * output_hz)):
        t = start_s + k / output_hz
        out.append(
            repeats.feed(fix(t, 51.0 + 1e-4 * math.floor(t * update_hz + 1e-9)), trusted=trusted)
        )
    return out


def test_a_10_hz_output_of_a_1_hz_engine_is_one_fix_of_evidence_a_second():
    repeats = RepeatFilter()
    feed_receiver(repeats, 5.0, output_hz=10.0, update_hz=1.0)
    assert repeats.update_period_s == pytest.approx(1.0)
    out = feed_receiver(repeats, 10.0, output_hz=10.0, update_hz=1.0, start_s=5.0)
    news = [interval for interval in out if interval is not None]
    assert len(news) == 10 and out[0::10] == news
    # Each news fix is a second after the one before: what the filter weighs it by.
    assert news == pytest.approx([1.0] * 10)


def test_a_freeze_longer_than_the_update_period_is_tested_from_the_window_on():
    repeats = RepeatFilter()
    feed_receiver(repeats, 5.0, output_hz=10.0, update_hz=1.0)
    feed_receiver(repeats, 0.1, output_hz=10.0, update_hz=1.0, start_s=5.0)  # a new position at 5 s
    frozen = [repeats.feed(fix(5.0 + k / 10.0, 51.0005), trusted=True) for k in range(1, 31)]
    tested = [5.0 + (k + 1) / 10.0 for k, interval in enumerate(frozen) if interval is not None]
    # The window is the period and half an output interval: 1.05 s.
    assert tested[0] == pytest.approx(1.1 + 5.0)
    assert len(tested) == 30 - 10  # every repeat from there on


def test_a_receiver_that_prints_each_solution_once_has_every_repeat_tested():
    repeats = RepeatFilter()
    feed_receiver(repeats, 3.0, output_hz=5.0, update_hz=5.0)
    assert repeats.update_period_s is None and repeats.window_s == 0.0
    assert repeats.feed(fix(3.0, 51.0 + 1e-4 * 14), trusted=True) == pytest.approx(0.2)


def test_the_window_is_bounded_whatever_the_trusted_fixes_showed():
    """A receiver (or a spoofer before the attack) changing position every 1.1 s or more: such
    intervals teach nothing, and no repeat is skipped past MAX_REPEAT_WINDOW_S."""
    for update_hz in (0.9, 0.5, 0.1):
        repeats = RepeatFilter()
        feed_receiver(repeats, 60.0, output_hz=10.0, update_hz=update_hz)
        assert repeats.window_s <= MAX_REPEAT_WINDOW_S
        last = repeats.feed(fix(60.0 + MAX_REPEAT_WINDOW_S, 51.0 + 1e-4 * 1000.0), trusted=True)
        assert last is not None


def test_untrusted_fixes_teach_nothing_and_a_change_after_silence_does_not_start_an_interval():
    repeats = RepeatFilter()
    feed_receiver(repeats, 10.0, output_hz=10.0, update_hz=2.0, trusted=False)
    assert not repeats.learned
    # After 7 s of silence the first position may be one computed before the receiver spoke
    # again: the interval from it to the next change is not the period.
    repeats = RepeatFilter()
    feed_receiver(repeats, 5.0, output_hz=10.0, update_hz=1.0)
    feed_receiver(repeats, 5.0, output_hz=10.0, update_hz=1.0, start_s=12.3)
    assert repeats.update_period_s == pytest.approx(1.0)
    assert min(repeats._changes) == pytest.approx(1.0)


# -- position only, 1-20 Hz -----------------------------------------------------------------------

RATES_HZ = (1.0, 2.0, 5.0, 10.0, 20.0)
CLEAN = [
    (scenario, rate, detector)
    for scenario in ("urban", "highway")
    for rate in RATES_HZ
    for detector in ("consistency", "paper")
]


@pytest.mark.parametrize(("scenario", "rate_hz", "detector"), slow_unless(set(), *CLEAN))
def test_a_position_only_receiver_raises_no_false_alarm(drive, scenario, rate_hz, detector):
    cfg = config(scenario, rate_hz)
    events, _ = run(drive(cfg), detector)
    counts = summary(events)
    assert alarms(events, cfg) == []
    # Every fix after the start was tested: position alone is enough.
    assert counts["fixes_tested"] >= counts["fixes"] - 10 * rate_hz
    assert counts.get("fixes_repeated", 0) == 0


ATTACKS = [
    (scenario, rate, kind)
    for scenario in ("urban", "highway")
    for rate in (1.0, 10.0)
    for kind in ("jump", "freeze")
]


def attack_spec(kind: str) -> AttackSpec:
    if kind == "jump":
        return AttackSpec(kind="jump", start_s=ATTACK_AT_S, jump_m=30.0)
    return AttackSpec(kind="freeze", start_s=ATTACK_AT_S, duration_s=3.0)


@pytest.mark.parametrize(
    ("scenario", "rate_hz", "kind"), slow_unless({("urban", 1.0, "freeze")}, *ATTACKS)
)
def test_a_30_m_jump_and_a_3_s_freeze_are_caught_within_3_s(drive, scenario, rate_hz, kind):
    cfg = config(scenario, rate_hz, attack=attack_spec(kind))
    events, _ = run(drive(cfg))
    assert_caught(events, cfg)


# -- fixes that repeat: 10 Hz output, a new position each second ----------------------------------


@pytest.mark.parametrize(
    ("scenario", "detector", "course"),
    slow_unless(
        {("highway", "consistency", "none")},
        ("urban", "consistency", "none"),
        ("highway", "consistency", "none"),
        ("highway", "consistency", "derived"),
        ("urban", "paper", "none"),
        ("highway", "paper", "none"),
    ),
)
def test_repeating_fixes_raise_no_false_alarm_and_count_as_repeated(
    drive, scenario, detector, course
):
    cfg = config(scenario, 10.0, update_hz=1.0)
    events, engine = run(drive(cfg), detector, course)
    counts = summary(events)
    assert alarms(events, cfg) == []
    # Nine epochs in ten repeat the second's position (the first second's too, before any
    # period is learned: the window is then its longest, 1.1 s).
    assert counts["fixes_repeated"] == pytest.approx(0.9 * counts["fixes"], abs=10)
    assert counts["fixes_tested"] >= DURATION_S - 10
    assert engine.repeats.update_period_s == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("scenario", [pytest.param("urban", marks=pytest.mark.slow), "highway"])
def test_a_freeze_of_a_repeating_receiver_is_caught_within_3_s(drive, scenario):
    """The freeze repeats the last position like the receiver's own repeats do: it is skipped
    for the update period (1.05 s) and tested from there."""
    cfg = config(scenario, 10.0, update_hz=1.0, attack=attack_spec("freeze"))
    events, _ = run(drive(cfg))
    assert_caught(events, cfg)


# -- logger gaps ----------------------------------------------------------------------------------

GAP = LoggerGap(start_s=30.0, duration_s=7.0)
AFTER_GAP_S = GAP.start_s + GAP.duration_s
JUMP_AFTER_GAP_S = AFTER_GAP_S + 60.0


@pytest.mark.slow
@pytest.mark.parametrize(("rate_hz", "update_hz"), [(1.0, None), (10.0, 1.0), (5.0, None)])
@pytest.mark.parametrize("detector", ["consistency", "paper"])
def test_a_7_s_logger_gap_at_motorway_speed_raises_no_false_alarm(
    drive, rate_hz, update_hz, detector
):
    cfg = config("highway", rate_hz, update_hz=update_hz, gaps=(GAP,))
    events, engine = run(drive(cfg), detector, record_trace=True)
    counts = summary(events)
    assert alarms(events, cfg) == []
    lost = [e for e in events if isinstance(e, GpsLost)]
    restored = [e for e in events if isinstance(e, GpsRestored)]
    assert len(lost) == len(restored) == 1 and restored[0].outage_s > GAP.duration_s
    assert counts["can_outages"] == 1
    # The pause of both logs costs at most the first fix after it (its time is 7 s from the
    # latest input, more than the engine takes unconfirmed).
    assert counts.get("gps_time_implausible", 0) <= 1
    tested_after = [
        p.time - cfg.start_time for p in engine.trace if p.time - cfg.start_time >= AFTER_GAP_S
    ]
    assert tested_after and tested_after[0] < AFTER_GAP_S + 10.0


def jump_after_gap(rate_hz: float) -> SimConfig:
    """A 30 m jump 60 s after the gap; at 10 Hz the receiver repeats (a new position a second)."""
    attack = AttackSpec(kind="jump", start_s=JUMP_AFTER_GAP_S, jump_m=30.0)
    update_hz = 1.0 if rate_hz > 1.0 else None
    return config("highway", rate_hz, update_hz=update_hz, gaps=(GAP,), attack=attack)


@pytest.mark.parametrize("rate_hz", [1.0, pytest.param(10.0, marks=pytest.mark.slow)])
def test_a_jump_60_s_after_a_7_s_logger_gap_is_caught(drive, rate_hz):
    cfg = jump_after_gap(rate_hz)
    events, _ = run(drive(cfg))
    times = alarms(events, cfg)
    assert times and times[0] >= JUMP_AFTER_GAP_S, f"alarms at {times}"
    assert times[0] - JUMP_AFTER_GAP_S <= DETECT_WITHIN_S


def test_the_simulated_gap_is_silent_in_both_logs(drive):
    cfg = jump_after_gap(1.0)
    prefix = drive(cfg)
    t0 = cfg.start_time
    fixes = [r.time - t0 for r in read_nmea_file(f"{prefix}.nmea") if r.timed]
    frames = [float(line[1:18]) - t0 for line in Path(f"{prefix}.log").read_text().splitlines()]
    for times in (fixes, frames):
        assert not [t for t in times if GAP.covers(t)]
        assert any(t < GAP.start_s for t in times) and any(t >= AFTER_GAP_S for t in times)


# -- the real IDF drives: position only, 1 Hz, logger gaps of up to 7.4 s -------------------------

IDF_DRIVES = ("20210215_072115", "20210215_170017", "20210217_072036")


@pytest.mark.slow
@pytest.mark.parametrize("name", IDF_DRIVES)
def test_the_idf_logger_gaps_are_survived(name):
    """Each gap the GPS file shows (no fix for more than the GPS timeout) is one gps_lost and one
    gps_restored, and fixes are tested again within 10 s of its end, whatever the alarm state.
    Not a clean-drive test: these drives raise alarms of their own (GPS runs ahead of the wheels
    by 0.8-1.3 s and the profile is uncalibrated)."""
    require_shared_data()
    folder = IDF / name
    if not (folder / "gps.nmea").exists():
        pytest.skip(f"{folder} not found")
    profile = load_profile(IDF / "idf.toml")
    engine = Engine(
        profile=profile,
        decoder=FrameDecoder(profile),
        detector_name="consistency",
        record_trace=True,
    )
    events = list(replay(engine, folder / "can0.log.gz", folder / "gps.nmea"))
    counts = summary(events)
    times = sorted({r.time for r in read_nmea_file(folder / "gps.nmea") if r.timed})
    timeout_s = profile.reconstruction.gps_timeout_s
    gaps = [(a, b) for a, b in itertools.pairwise(times) if b - a > timeout_s]
    assert len(gaps) >= 2
    assert counts["gps_lost"] == len(gaps)
    restored = [e for e in events if isinstance(e, GpsRestored)]
    assert [e.time for e in restored] == pytest.approx([b for _, b in gaps], abs=0.01)
    tested = [p.time for p in engine.trace]
    for _, end in gaps:
        assert any(end <= t < end + 10.0 for t in tested), f"no fix tested after the gap at {end}"
    assert counts["bad_inputs"] == 0
    assert not any(engine.unaccounted().values())


def test_the_simulate_command_takes_and_records_the_receiver_and_the_gaps(tmp_path):
    prefix = tmp_path / "r"
    args = ["--out", str(prefix), "--profile", str(DEMO), "--duration", "20", "--gps-rate", "20"]
    args += ["--gps-update-rate", "4", "--gps-position-only", "--logger-gap", "5,2"]
    args += ["--logger-gap", "12,1.5"]
    assert main(["simulate", *args]) == 0
    first = {ext: Path(f"{prefix}{ext}").read_bytes() for ext in (".log", ".nmea", ".json")}
    meta = json.loads(first[".json"])
    assert meta["gps"]["update_hz"] == 4.0 and meta["gps"]["position_only"] is True
    assert [g["duration_s"] for g in meta["gps"]["logger_gaps"]] == [2.0, 1.5]
    # 20 s at 20 Hz, less the 3.5 s of gaps.
    assert first[".nmea"].count(b"RMC") == 20 * (20 - 3.5)
    command = meta["command"].split()
    assert main(command[1:]) == 0
    assert {ext: Path(f"{prefix}{ext}").read_bytes() for ext in first} == first
    assert main(["simulate", *args[:8], "--gps-update-rate", "30"]) == 2
