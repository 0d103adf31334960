"""replay --gps-offset: the GPS log's clock against the CAN log's, estimated or given, and applied.

A known offset put on a drive's fix times is found; an attack on a minority of the drive does not
move the estimate and is still detected; a drive that does not show the offset is refused.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from canspoofd.cli import main
from canspoofd.commands.replay import parse_gps_offset
from canspoofd.core.decode import FrameDecoder, load_dbc
from canspoofd.core.engine import Engine
from canspoofd.core.nmea import (
    format_ddmmyy,
    format_sentence,
    format_time_of_day,
    parse_ddmmyy,
    parse_time_of_day,
    utc_seconds,
)
from canspoofd.errors import GpsOffsetError
from canspoofd.model.events import GpsOffset, Position, Started
from canspoofd.model.profile import load_profile
from canspoofd.model.samples import GpsFix, SpeedSample
from canspoofd.offline.gps_offset import (
    _OdometerWindow,
    estimate_gps_offset,
    estimate_gps_offset_from_logs,
    shift_fix,
)
from canspoofd.offline.replay import Drive, load_drive, replay
from canspoofd.sim.simulate import DEFAULT_START_TIME, AttackSpec, SimConfig, simulate, write_drive
from conftest import FIXTURES, IDF, PROFILES

DEMO = PROFILES / "demo.toml"
MAX_CAN_GAP_S = 0.5  # the profiles' default
# The bundled drives are 150 s: segments of 30 s give five.
FIXTURE_SEGMENT_S = 30.0
TOLERANCE_S = 0.1


@pytest.fixture(scope="module")
def urban() -> Drive:
    profile = load_profile(DEMO)
    return load_drive(profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea")


def _estimate(drive: Drive, fixes: list[GpsFix] | None = None, **kwargs: float):
    return estimate_gps_offset(
        drive.samples,
        drive.fixes if fixes is None else fixes,
        max_can_gap_s=MAX_CAN_GAP_S,
        **{"segment_s": FIXTURE_SEGMENT_S, **kwargs},
    )


# -- the estimate -------------------------------------------------------------------------------


@pytest.mark.parametrize("shift_s", [1.0, -0.7])
def test_a_known_shift_of_the_fix_times_is_found(urban, shift_s):
    # Fixes stamped shift_s late: the GPS log's clock is shift_s ahead of the CAN log's.
    late = urban.with_gps_offset(-shift_s)
    assert late.fixes[0].time == pytest.approx(urban.fixes[0].time + shift_s)
    estimate = _estimate(late)
    assert estimate.offset_s == pytest.approx(shift_s, abs=TOLERANCE_S)
    assert 0.0 < estimate.sigma_s < TOLERANCE_S
    assert len(estimate.used) >= 3
    assert estimate.event(0.0).samples == sum(s.chords for s in estimate.used) > 0


def test_the_logs_as_stamped_have_no_offset(urban):
    assert _estimate(urban).offset_s == pytest.approx(0.0, abs=TOLERANCE_S)


def test_a_step_of_the_offset_after_the_midpoint_does_not_move_the_estimate(urban):
    """A delay attack from 115 s of 150 s: the last of five segments sees it, the median not."""
    onset = urban.fixes[0].time + 115.0
    stepped = [
        shift_fix(f, -3.0) if f.time >= onset else f for f in urban.with_gps_offset(-1.0).fixes
    ]
    estimate = _estimate(urban, stepped)
    assert estimate.offset_s == pytest.approx(1.0, abs=TOLERANCE_S)
    last = estimate.segments[-1]
    assert last.offset_s == pytest.approx(4.0, abs=TOLERANCE_S)


def _steady_drive(duration_s: float = 900.0) -> tuple[list[SpeedSample], list[GpsFix]]:
    """20 m/s due north for 15 minutes: the speed never changes, so no lag can be seen in it."""
    t0, speed = DEFAULT_START_TIME, 20.0
    samples = [SpeedSample(t0 + k * 0.02, speed) for k in range(int(duration_s / 0.02))]
    metres_per_deg = 111_000.0
    fixes = [
        GpsFix(t0 + k, 42.0 + speed * k / metres_per_deg, -83.0, utc_time=t0 + k)
        for k in range(int(duration_s))
    ]
    return samples, fixes


def test_a_drive_at_one_speed_is_refused_with_what_to_do():
    samples, fixes = _steady_drive()
    with pytest.raises(GpsOffsetError, match=r"0 change speed enough.*pass --gps-offset SECONDS"):
        estimate_gps_offset(samples, fixes, max_can_gap_s=MAX_CAN_GAP_S)


def test_a_drive_too_short_for_three_segments_is_refused(urban):
    with pytest.raises(GpsOffsetError, match=r"of its 1 segments of 120 s, 1 change"):
        estimate_gps_offset(urban.samples, urban.fixes, max_can_gap_s=MAX_CAN_GAP_S)


def test_no_speed_samples_is_refused_naming_the_profile(urban):
    wheels = [s for s in urban.samples if not isinstance(s, SpeedSample)]
    with pytest.raises(GpsOffsetError, match=r"0 CAN speed samples.*\[can\.speed\]"):
        estimate_gps_offset(wheels, urban.fixes, max_can_gap_s=MAX_CAN_GAP_S)


def test_shifting_a_fix_moves_its_time_and_its_receiver_utc():
    fix = GpsFix(100.0, 42.0, -83.0, utc_time=100.2)
    assert shift_fix(fix, 0.5) == replace(fix, time=99.5, utc_time=pytest.approx(99.7))
    bare = GpsFix(100.0, 42.0, -83.0)
    assert shift_fix(bare, -1.0) == replace(bare, time=101.0)


# -- the command line ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "value"), [("auto", "auto"), (" AUTO ", "auto"), ("-0.8", -0.8), ("1", 1.0)]
)
def test_gps_offset_takes_auto_or_seconds(text, value):
    assert parse_gps_offset(text) == value


@pytest.mark.parametrize("text", ["soon", "", "nan", "inf", "1s"])
def test_gps_offset_refuses_anything_else(text):
    with pytest.raises(argparse.ArgumentTypeError, match="neither auto nor a number of seconds"):
        parse_gps_offset(text)


def _snippet(tmp_path: Path, lines: int = 2000) -> tuple[Path, Path]:
    """Ten seconds of CAN of the clean urban drive, and its whole NMEA file."""
    can = tmp_path / "drive.log"
    with (FIXTURES / "clean_urban.log").open() as handle:
        can.write_text("".join(next(handle) for _ in range(lines)))
    return can, FIXTURES / "clean_urban.nmea"


def _replay_args(can: Path, nmea: Path, events: Path, *extra: str) -> list[str]:
    return [
        "replay",
        "--can",
        str(can),
        "--gps",
        str(nmea),
        "--profile",
        str(DEMO),
        "--events",
        str(events),
        "--quiet",
        *extra,
    ]


def test_garbage_for_gps_offset_is_a_usage_error(tmp_path, capsys):
    can, nmea = _snippet(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(_replay_args(can, nmea, tmp_path / "e.jsonl", "--gps-offset", "soon"))
    assert exit_.value.code == 2
    assert "argument --gps-offset: 'soon' is neither auto nor" in capsys.readouterr().err


def test_auto_on_a_drive_that_does_not_show_it_says_to_give_it(tmp_path, capsys):
    can, nmea = _snippet(tmp_path)
    assert main(_replay_args(can, nmea, tmp_path / "e.jsonl", "--gps-offset", "auto")) == 2
    err = capsys.readouterr().err
    assert err.startswith("canspoofd: error: the GPS offset cannot be estimated")
    assert "pass --gps-offset SECONDS" in err and "Traceback" not in err


def test_a_given_offset_moves_every_fix_and_is_said_after_started(tmp_path):
    can, nmea = _snippet(tmp_path)
    profile = load_profile(DEMO)

    def run(offset: GpsOffset | None):
        engine = Engine(profile=profile, decoder=FrameDecoder(profile), positions=True)
        return list(replay(engine, can, nmea, gps_offset=offset))

    plain = run(None)
    moved = run(GpsOffset(time=0.0, offset_s=0.5, method="given"))
    assert isinstance(moved[0], Started) and isinstance(moved[1], GpsOffset)
    assert moved[1].time == moved[0].time and moved[1].offset_s == 0.5
    assert not any(isinstance(e, GpsOffset) for e in plain)
    gps_times = [
        [e.time for e in events if isinstance(e, Position) and e.source == "gps"]
        for events in (plain, moved)
    ]
    assert len(gps_times[0]) == len(gps_times[1]) > 100
    assert all(b == pytest.approx(a - 0.5) for a, b in zip(*gps_times, strict=True))
    assert plain[-1].counts["fixes"] == moved[-1].counts["fixes"]


# -- ten-minute simulated drives through the command: slow --------------------------------------

SIM_S = 600.0
ATTACK_ONSET_S = 400.0  # after two thirds: two of five segments see it
SIM_START = DEFAULT_START_TIME + 3600.0  # no shifted fix crosses midnight


def shifted_nmea(lines: list[str], shift_s: float) -> list[str]:
    """RMC and GGA lines with their UTC moved by ``shift_s`` (a GGA takes the RMC's date)."""
    out, date = [], None
    for line in lines:
        fields = line.strip()[1:].split("*")[0].split(",")
        kind = fields[0][2:]
        if kind == "RMC":
            date = parse_ddmmyy(fields[9])
        if kind in ("RMC", "GGA") and date is not None:
            utc = utc_seconds(date, parse_time_of_day(fields[1])) + shift_s
            fields[1] = format_time_of_day(utc)
            if kind == "RMC":
                fields[9] = format_ddmmyy(utc)
        out.append(format_sentence(",".join(fields)))
    return out


@pytest.fixture(scope="module")
def sim_files(tmp_path_factory) -> dict[str, tuple[Path, Path]]:
    """A clean and a delay-attacked ten-minute urban drive, and their GPS logs stamped late or
    early: name -> (CAN log, NMEA file)."""
    profile = load_profile(DEMO)
    root = tmp_path_factory.mktemp("gps_offset")
    files: dict[str, tuple[Path, Path]] = {}
    attack = AttackSpec(kind="delay", start_s=ATTACK_ONSET_S, delay_s=3.0)
    for name, spec in (("clean", AttackSpec()), ("delay", attack)):
        sim = simulate(
            SimConfig(duration_s=SIM_S, seed=11, start_time=SIM_START, attack=spec), profile
        )
        log, nmea, _ = write_drive(sim, root / name, command=["test"], profile_path=str(DEMO))
        files[name] = (log, nmea)
        for shift_s in (1.0, -0.7) if name == "clean" else (1.0,):
            moved = root / f"{name}{shift_s:+.1f}.nmea"
            moved.write_text(
                "".join(f"{line}\n" for line in shifted_nmea(list(sim.gps.lines), shift_s))
            )
            files[f"{name}{shift_s:+.1f}"] = (log, moved)
    return files


@pytest.fixture(scope="module")
def replayed(sim_files, tmp_path_factory) -> Callable[..., list[dict]]:
    """The events of ``canspoofd replay`` on a simulated drive, each replay run once."""
    root = tmp_path_factory.mktemp("events")

    @functools.cache
    def events(name: str, *extra: str) -> list[dict]:
        path = root / f"{name}{''.join(extra)}.jsonl"
        assert main(_replay_args(*sim_files[name], path, *extra)) == 0
        return [json.loads(line) for line in path.read_text().splitlines()]

    return events


def _alerts(events: list[dict]) -> list[tuple[str, str, float]]:
    return [
        (e["event"], e.get("test", ""), e["time"])
        for e in events
        if e["event"] in ("spoofing_detected", "spoofing_cleared")
    ]


def _same_alerts(a: list[tuple[str, str, float]], b: list[tuple[str, str, float]]) -> bool:
    return len(a) == len(b) and all(
        x[:2] == y[:2] and abs(x[2] - y[2]) < 2 * TOLERANCE_S for x, y in zip(a, b, strict=True)
    )


@pytest.mark.slow
@pytest.mark.parametrize("shift_s", [1.0, -0.7])
def test_auto_on_a_shifted_drive_gives_the_alerts_of_the_drive_as_stamped(replayed, shift_s):
    name = f"clean{shift_s:+.1f}"
    as_stamped = _alerts(replayed("clean"))
    auto = replayed(name, "--gps-offset", "auto")
    assert [e["event"] for e in auto[:2]] == ["started", "gps_offset"]
    assert auto[1]["method"] == "auto"
    assert auto[1]["offset_s"] == pytest.approx(shift_s, abs=TOLERANCE_S)
    assert 0.0 < auto[1]["sigma_s"] < TOLERANCE_S
    assert _same_alerts(_alerts(auto), as_stamped)


@pytest.mark.slow
def test_a_given_offset_does_what_auto_does(replayed):
    given = replayed("clean+1.0", "--gps-offset", "1.0")
    assert given[1]["event"] == "gps_offset" and given[1]["method"] == "given"
    assert given[1]["offset_s"] == 1.0 and given[1]["sigma_s"] is None
    assert _same_alerts(_alerts(given), _alerts(replayed("clean")))


@pytest.mark.slow
def test_a_shifted_drive_replayed_as_stamped_raises_false_alarms(replayed):
    """Why the option exists: a second between the two clocks is an alarm on a clean drive."""
    assert not _alerts(replayed("clean"))
    assert [a for a in _alerts(replayed("clean+1.0")) if a[0] == "spoofing_detected"]


@pytest.mark.slow
def test_a_delay_attack_after_two_thirds_is_still_detected_with_auto(replayed):
    onset = SIM_START + ATTACK_ONSET_S
    as_stamped = _alerts(replayed("delay"))
    auto = replayed("delay+1.0", "--gps-offset", "auto")
    assert auto[1]["offset_s"] == pytest.approx(1.0, abs=TOLERANCE_S)
    detected = [a for a in _alerts(auto) if a[0] == "spoofing_detected"]
    assert detected, "the delay attack was not detected"
    assert onset <= detected[0][2] < onset + 10.0
    assert detected[0][:2] == next(a for a in as_stamped if a[0] == "spoofing_detected")[:2]


# -- the real drives: slow, and only where ../shared/data is --------------------------------------

# The IDF data's README: its GPS positions run ahead of the wheel speeds and the steering by about
# these (seconds), which is a negative offset of the GPS log's clock.
IDF_AHEAD_S = {"20210215_072115": 0.8, "20210215_170017": 1.0, "20210217_072036": 1.3}


@pytest.mark.slow
@pytest.mark.parametrize("drive", sorted(IDF_AHEAD_S))
def test_the_idf_drives_offsets_are_their_readmes(drive):
    folder = IDF / drive
    if not (folder / "gps.nmea").exists():
        pytest.skip(f"the IDF drives are not at {IDF} (only in the development workspace)")
    profile = load_profile(IDF / "idf.toml")
    decoded = load_drive(profile, folder / "can0.log.gz", folder / "gps.nmea")
    estimate = estimate_gps_offset(
        decoded.samples, decoded.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
    )
    assert estimate.offset_s == pytest.approx(-IDF_AHEAD_S[drive], abs=0.25)
    assert math.isfinite(estimate.sigma_s) and estimate.sigma_s < 0.25


# -- the estimate from the files, streamed ------------------------------------------------------


def _shifted_fixture(tmp_path: Path, shift_s: float) -> Path:
    lines = (FIXTURES / "clean_urban.nmea").read_text().splitlines()
    moved = tmp_path / f"shifted{shift_s:+.1f}.nmea"
    moved.write_text("".join(f"{line}\n" for line in shifted_nmea(lines, shift_s)))
    return moved


@pytest.mark.parametrize("shift_s", [0.0, 1.0, -0.7])
def test_the_streamed_estimate_is_the_in_memory_one_exactly(tmp_path, shift_s):
    profile = load_profile(DEMO)
    can = FIXTURES / "clean_urban.log"
    nmea = _shifted_fixture(tmp_path, shift_s)
    drive = load_drive(profile, can, nmea)
    whole = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=MAX_CAN_GAP_S, segment_s=FIXTURE_SEGMENT_S
    )
    streamed = estimate_gps_offset_from_logs(profile, can, nmea, segment_s=FIXTURE_SEGMENT_S)
    assert streamed == whole
    assert streamed.offset_s == pytest.approx(shift_s, abs=TOLERANCE_S)


def test_the_streamed_odometer_spans_many_chunks_and_drops_them(tmp_path, monkeypatch):
    # Chunks of 64 samples: every segment's window is cut from several, and old ones are dropped.
    monkeypatch.setattr(_OdometerWindow, "CHUNK", 64)
    dropped = []
    real_drop = _OdometerWindow.drop_before

    def drop_before(self, time):
        before = len(self._chunks)
        real_drop(self, time)
        dropped.append(before - len(self._chunks))

    monkeypatch.setattr(_OdometerWindow, "drop_before", drop_before)
    profile = load_profile(DEMO)
    can, nmea = FIXTURES / "clean_urban.log", _shifted_fixture(tmp_path, 1.0)
    drive = load_drive(profile, can, nmea)
    whole = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=MAX_CAN_GAP_S, segment_s=FIXTURE_SEGMENT_S
    )
    assert estimate_gps_offset_from_logs(profile, can, nmea, segment_s=FIXTURE_SEGMENT_S) == whole
    assert sum(dropped) > 10


def test_a_can_log_out_of_time_order_is_estimated_as_the_whole_drive_is(tmp_path):
    # Two lines swapped: the streamed pass cannot take it and sorts the drive in memory instead.
    lines = (FIXTURES / "clean_urban.log").read_text().splitlines(keepends=True)
    profile = load_profile(DEMO)
    speed = load_dbc(profile.dbc_path, strict=profile.dbc_strict).get_message_by_name(
        profile.speed.message
    )
    speed_id = f" {speed.frame_id:03X}#"
    at = [i for i, line in enumerate(lines) if speed_id in line][500:502]
    lines[at[0]], lines[at[1]] = lines[at[1]], lines[at[0]]
    can = tmp_path / "swapped.log"
    can.write_text("".join(lines))
    nmea = _shifted_fixture(tmp_path, -0.7)
    drive = load_drive(profile, can, nmea)
    whole = estimate_gps_offset(
        drive.samples, drive.fixes, max_can_gap_s=MAX_CAN_GAP_S, segment_s=FIXTURE_SEGMENT_S
    )
    assert estimate_gps_offset_from_logs(profile, can, nmea, segment_s=FIXTURE_SEGMENT_S) == whole


def test_the_streamed_estimate_refuses_what_the_in_memory_one_refuses(tmp_path):
    profile = load_profile(DEMO)
    nmea = tmp_path / "none.nmea"
    nmea.write_text("")
    with pytest.raises(GpsOffsetError, match="0 GPS fixes"):
        estimate_gps_offset_from_logs(profile, FIXTURES / "clean_urban.log", nmea)
    with pytest.raises(GpsOffsetError, match="3 are needed"):
        estimate_gps_offset_from_logs(
            profile, FIXTURES / "clean_urban.log", FIXTURES / "clean_urban.nmea"
        )
