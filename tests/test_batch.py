"""`canspoofd batch`: a folder or a manifest of simulated drives, on local processes and on a real
Dask cluster (a scheduler and two workers started here as processes).

Each drive's events must be byte for byte what `canspoofd replay` writes for it; a drive that
cannot run is a row with its error.
"""

from __future__ import annotations

import csv
import io
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from canspoofd.cli import main
from canspoofd.commands.batch import NOT_ALL_RAN, ProgressBar
from canspoofd.commands.progress import MIN_INTERVAL_S
from canspoofd.offline.batch import DriveRow, discover, read_manifest
from conftest import PROFILES

DEMO = PROFILES / "demo.toml"
DURATION_S = "40"
# name -> simulate's arguments: two cars' folders, a clean drive each, and an attack at 20 s.
DRIVES = {
    "clean": ("--scenario", "urban", "--seed", "1"),
    "jump": ("--scenario", "urban", "--seed", "3", "--attack", "jump", "--attack-start", "20"),
    "car2/highway": ("--scenario", "highway", "--seed", "2"),
}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fleet")
    for name, options in DRIVES.items():
        assert (
            main(["simulate", "--out", str(root / name), "--duration", DURATION_S, *options]) == 0
        )
    return root


@pytest.fixture(scope="module")
def local_run(fleet: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local")
    status = main(
        ["batch", str(fleet), "--out", str(out), "--profile", str(DEMO), "--jobs", "2", "--quiet"]
    )
    assert status == 0
    return out


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with (out / "summary.csv").open() as handle:
        return {row["drive"]: row for row in csv.DictReader(handle)}


def _replay(can: Path, nmea: Path, events: Path, *extra: str) -> bytes:
    args = ["--can", str(can), "--gps", str(nmea), "--profile", str(DEMO), "--quiet"]
    main(["replay", *args, "--events", str(events), *extra])
    return events.read_bytes()


@pytest.mark.slow
def test_local_batch_writes_what_replay_writes_for_each_drive(fleet, local_run, tmp_path):
    rows = _rows(local_run)
    assert sorted(rows) == sorted(DRIVES)
    for name in DRIVES:
        expected = _replay(
            fleet / f"{name}.log", fleet / f"{name}.nmea", tmp_path / f"{name.replace('/', '_')}"
        )
        assert (local_run / rows[name]["events"]).read_bytes() == expected, name
        truth = json.loads((fleet / f"{name}.json").read_text())
        assert int(rows[name]["frames"]) == truth["can"]["frames"]
        assert int(rows[name]["fixes"]) == truth["gps"]["epochs"]
        assert rows[name]["status"] == "ok"
        assert rows[name]["bad_inputs"] == "0"
        assert abs(float(rows[name]["duration_s"]) - float(DURATION_S)) < 0.5
    # The jump is caught after it starts: alarms, none of them false. The clean drives: none.
    assert int(rows["jump"]["alarms"]) >= 1
    assert rows["jump"]["false_alarm_free"] == "yes"
    assert rows["clean"]["alarms"] == rows["car2/highway"]["alarms"] == "0"
    table = (local_run / "summary.md").read_text()
    assert table.startswith("3 drives: 3 ok, 0 with nothing tested, 0 failed")
    assert "| car2/highway | ok | 40.0 s |" in table


@pytest.mark.slow
def test_a_manifest_runs_its_drives_with_their_own_profile_and_gps_offset(
    fleet, local_run, tmp_path
):
    manifest = tmp_path / "fleet.csv"
    manifest.write_text(
        "name,can,nmea,profile,gps_offset\n"
        f"first,{fleet / 'clean.log'},{fleet / 'clean.nmea'},{DEMO},\n"
        # Relative to the manifest's folder; an offset of 0.5 s, as replay --gps-offset takes it.
        f"shifted,{os.path.relpath(fleet / 'jump.log', tmp_path)},"
        f"{os.path.relpath(fleet / 'jump.nmea', tmp_path)},{DEMO},0.5\n"
    )
    out = tmp_path / "out"
    assert main(["batch", str(manifest), "--out", str(out), "--quiet", "--jobs", "2"]) == 0
    assert (out / "first.jsonl").read_bytes() == (local_run / "clean.jsonl").read_bytes()
    shifted = _replay(
        fleet / "jump.log", fleet / "jump.nmea", tmp_path / "shifted", "--gps-offset", "0.5"
    )
    assert (out / "shifted.jsonl").read_bytes() == shifted
    offsets = [json.loads(line) for line in shifted.splitlines() if b'"gps_offset"' in line]
    assert [e["offset_s"] for e in offsets] == [0.5]

    # The same drives from a TOML manifest, its top-level profile for both.
    toml = tmp_path / "fleet.toml"
    toml.write_text(
        f'profile = "{DEMO}"\n'
        + "".join(
            f'[[drive]]\nname = "{name}"\n'
            f'can = "{fleet / drive}.log"\nnmea = "{fleet / drive}.nmea"\n'
            for name, drive in (("first", "clean"), ("shifted", "jump"))
        )
        + "gps_offset = 0.5\n"
    )
    again = tmp_path / "again"
    assert main(["batch", str(toml), "--out", str(again), "--quiet", "--jobs", "1"]) == 0
    for name in ("first", "shifted"):
        assert (again / f"{name}.jsonl").read_bytes() == (out / f"{name}.jsonl").read_bytes()
    assert (again / "summary.csv").read_text() == (out / "summary.csv").read_text()


def test_a_drive_that_fails_is_a_row_and_the_others_run(fleet, tmp_path):
    root = tmp_path / "drives"
    root.mkdir()
    for ext in (".log", ".nmea", ".json"):
        shutil.copy(fleet / f"clean{ext}", root / f"good{ext}")
        shutil.copy(fleet / f"clean{ext}", root / f"badprofile{ext}")
    # Each drive's own profile beside it: the good one a copy of the demo car's.
    shutil.copy(DEMO, root / "profile.toml")
    shutil.copy(PROFILES / "canspoofd_demo.dbc", root / "canspoofd_demo.dbc")
    (root / "badprofile.toml").write_text("[vehicle]\nwheelbase_m = 'long'\n")
    (root / "noise.log").write_bytes(random.Random(12).randbytes(5000))
    shutil.copy(fleet / "clean.nmea", root / "noise.nmea")
    shutil.copy(fleet / "clean.log", root / "alone.log")
    out = tmp_path / "out"
    assert main(["batch", str(root), "--out", str(out), "--quiet"]) == NOT_ALL_RAN
    rows = _rows(out)
    assert rows["good"]["status"] == "ok"
    replayed = _replay(root / "good.log", root / "good.nmea", tmp_path / "good")
    assert (out / "good.jsonl").read_bytes() == replayed
    assert rows["badprofile"]["status"] == "failed"
    assert "badprofile.toml" in rows["badprofile"]["error"]
    assert not (out / "badprofile.jsonl").exists() or rows["badprofile"]["events"] == ""
    assert rows["noise"]["status"] == "nothing tested"
    assert "no speed or steering sample" in rows["noise"]["error"]
    assert int(rows["noise"]["bad_inputs"]) > 0
    assert rows["alone"]["status"] == "failed"
    assert "no NMEA file beside" in rows["alone"]["error"]

    manifest = tmp_path / "bad.csv"
    manifest.write_text(
        "can,nmea,profile,gps_offset,name\n"
        f"{root / 'missing.log'},{root / 'good.nmea'},{DEMO},\n"
        f"{root / 'good.log'},{root / 'good.nmea'},{DEMO},soon\n"
        f"{root / 'good.log'},{root / 'good.nmea'},,\n"
        # A name is a path under --out, and may not lead out of it.
        f"{root / 'good.log'},{root / 'good.nmea'},{DEMO},,../escape\n"
    )
    out = tmp_path / "manifest_out"
    assert main(["batch", str(manifest), "--out", str(out), "--quiet"]) == NOT_ALL_RAN
    rows = _rows(out)
    assert rows["missing"]["status"] == "failed"
    assert "missing.log" in rows["missing"]["error"]
    assert rows["good"]["status"] == "failed"
    assert "neither auto nor a number" in rows["good"]["error"]
    assert rows["good~2"]["status"] == "failed"
    assert "no profile given" in rows["good~2"]["error"]
    assert rows["../escape"]["status"] == "failed"
    assert "leads out of --out" in rows["../escape"]["error"]
    assert not (tmp_path / "escape.jsonl").exists()


def test_discovery_names_drives_by_path_and_finds_the_nearest_profile(tmp_path):
    for drive in ("a/x", "a/b/y", "z"):
        (tmp_path / f"{drive}.log.gz").parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f"{drive}.log.gz").write_bytes(b"")
        (tmp_path / f"{drive}.nmea").write_text("")
    (tmp_path / "a" / "profile.toml").write_text("")
    (tmp_path / "a" / "b" / "y.toml").write_text("")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.log").write_text("")
    specs = {s.name: s for s in discover(tmp_path, profile=None, skip=tmp_path / "out")}
    assert sorted(specs) == ["a/b/y", "a/x", "z"]
    assert specs["a/x"].profile == tmp_path / "a" / "profile.toml"
    assert specs["a/b/y"].profile == tmp_path / "a" / "b" / "y.toml"
    assert specs["z"].profile is None
    assert "give --profile" in (specs["z"].problem or "")
    (tmp_path / "z.asc").write_text("")
    twice = {s.name: s for s in discover(tmp_path, profile=DEMO, skip=tmp_path / "out")}["z"]
    assert "more than one file for drive z: z.asc, z.log.gz" in (twice.problem or "")
    (tmp_path / "z.asc").unlink()
    everyone = discover(tmp_path, profile=DEMO, skip=tmp_path / "out")
    assert {s.profile for s in everyone} == {DEMO}
    assert all(s.problem is None for s in everyone)


def test_a_manifest_with_unknown_columns_is_refused_with_the_columns_it_takes(tmp_path):
    from canspoofd.errors import SourceError

    manifest = tmp_path / "m.csv"
    manifest.write_text("can_log,nmea\na.log,a.nmea\n")
    with pytest.raises(SourceError, match="unknown columns can_log; no can column"):
        read_manifest(manifest, profile=None)


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_shows_drives_and_rate_only_on_a_tty():
    tty = _Tty()
    bar = ProgressBar(2, 2000, tty, quiet=False)
    time.sleep(2 * MIN_INTERVAL_S)  # the bar draws no more often than that
    bar.done(DriveRow("a", "failed"), 1000)
    time.sleep(2 * MIN_INTERVAL_S)
    bar.done(DriveRow("b", "ok", frames=10_000), 1000)
    bar.close()
    assert "1/2 drives, 1 not ok" in tty.getvalue()
    assert "2/2 drives, 1 not ok" in tty.getvalue()
    assert " frames/s" in tty.getvalue()
    for stream, quiet in ((io.StringIO(), False), (_Tty(), True)):
        silent = ProgressBar(1, 10, stream, quiet=quiet)
        silent.done(DriveRow("a", "ok", frames=1), 10)
        silent.close()
        assert stream.getvalue() == ""


def test_without_dask_the_scheduler_option_names_the_extra(fleet, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # what `import distributed` then raises
    status = main(
        [
            "batch",
            str(fleet),
            "--out",
            str(tmp_path),
            "--profile",
            str(DEMO),
            "--scheduler",
            "tcp://127.0.0.1:1",
        ]
    )
    assert status == 2
    assert "pip install 'canspoofd[fleet]'" in capsys.readouterr().err


def _start(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


@pytest.mark.slow
def test_a_real_dask_cluster_gives_what_the_local_run_gives(fleet, local_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    scheduler_file = tmp_path / "scheduler.json"
    processes = [
        _start(
            "distributed.cli.dask_scheduler",
            *("--host", "127.0.0.1", "--port", "0", "--no-dashboard"),
            *("--scheduler-file", str(scheduler_file)),
        )
    ]
    try:
        deadline = time.monotonic() + 60.0
        while not scheduler_file.exists():
            assert processes[0].poll() is None, "the Dask scheduler exited"
            assert time.monotonic() < deadline, "the Dask scheduler wrote no scheduler file"
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(2):
            processes.append(
                _start(
                    "distributed.cli.dask_worker",
                    address,
                    *("--nworkers", "1", "--nthreads", "1", "--no-dashboard"),
                    *("--local-directory", str(tmp_path / "workers")),
                )
            )
        with distributed.Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
            assert len(client.scheduler_info()["workers"]) == 2
        out = tmp_path / "dask"
        status = main(
            [
                "batch",
                str(fleet),
                "--out",
                str(out),
                "--profile",
                str(DEMO),
                "--quiet",
                "--scheduler",
                address,
            ]
        )
        assert status == 0
        assert (out / "summary.csv").read_text() == (local_run / "summary.csv").read_text()
        assert (out / "summary.md").read_text() == (local_run / "summary.md").read_text()
        for name in DRIVES:
            assert (out / f"{name}.jsonl").read_bytes() == (
                local_run / f"{name}.jsonl"
            ).read_bytes()
    finally:
        for process in reversed(processes):
            process.terminate()
        for process in processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
