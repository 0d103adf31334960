"""Compressed logs: ``.log.gz`` and ``.nmea.gz`` replay as their plain files do, and a stream cut
short is one counted line (CAN) or an error that says what to do (NMEA), never a traceback."""

from __future__ import annotations

import gzip
from pathlib import Path

import pytest

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.data import find_fixture
from canspoofd.errors import SourceError
from canspoofd.model.profile import load_profile
from canspoofd.offline.replay import replay
from canspoofd.sources.logs import BadLine, read_can_log, read_nmea_file
from conftest import FIXTURES


def _gzip(src: Path, dst: Path, *, cut_bytes: int = 0) -> Path:
    data = gzip.compress(src.read_bytes())
    dst.write_bytes(data[: len(data) - cut_bytes] if cut_bytes else data)
    return dst


def _events(can_log: Path, nmea: Path, profile_path: Path) -> list[str]:
    profile = load_profile(profile_path)
    engine = Engine(profile=profile, decoder=FrameDecoder(profile))
    return [e.to_json() for e in replay(engine, can_log, nmea)]


def test_a_gzipped_drive_replays_to_the_same_events_as_the_plain_one(tmp_path: Path) -> None:
    fixture = find_fixture("attack_jump", FIXTURES)
    can_gz = _gzip(fixture.can_log, tmp_path / "attack_jump.log.gz")
    nmea_gz = _gzip(fixture.nmea, tmp_path / "attack_jump.nmea.gz")
    plain = _events(fixture.can_log, fixture.nmea, fixture.profile_path)
    assert any('"spoofing_detected"' in e for e in plain)
    assert _events(can_gz, nmea_gz, fixture.profile_path) == plain


def test_a_can_log_cut_short_ends_with_one_truncated_line(tmp_path: Path) -> None:
    fixture = find_fixture("clean_urban", FIXTURES)
    whole = list(read_can_log(fixture.can_log))
    cut = list(read_can_log(_gzip(fixture.can_log, tmp_path / "cut.log.gz", cut_bytes=200)))
    bad = [r for r in cut if isinstance(r, BadLine)]
    assert [b.reason for b in bad] == ["truncated"]
    assert cut[-1] is bad[0]
    # What was read before the cut is every frame up to it, unchanged.
    assert 0.9 * len(whole) < len(cut) - 1 < len(whole)
    assert cut[:-1] == whole[: len(cut) - 1]


def test_an_nmea_file_cut_short_is_an_error_naming_the_file(tmp_path: Path) -> None:
    fixture = find_fixture("clean_urban", FIXTURES)
    path = _gzip(fixture.nmea, tmp_path / "cut.nmea.gz", cut_bytes=200)
    with pytest.raises(SourceError, match=r"cut\.nmea\.gz ends early.*zcat"):
        list(read_nmea_file(path))


def test_a_replay_of_a_cut_log_counts_the_cut_as_one_bad_line_not_a_frame(tmp_path: Path) -> None:
    fixture = find_fixture("clean_urban", FIXTURES)
    cut = _gzip(fixture.can_log, tmp_path / "cut.log.gz", cut_bytes=200)
    frames = sum(not isinstance(r, BadLine) for r in read_can_log(cut))
    profile = load_profile(fixture.profile_path)
    engine = Engine(profile=profile, decoder=FrameDecoder(profile))
    list(replay(engine, cut, fixture.nmea))
    assert engine.counts["can_truncated"] == 1
    assert engine.counts["frames"] == frames
    assert engine.bad_inputs == 1
    assert not any(engine.unaccounted().values())  # every input counted once
