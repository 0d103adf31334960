"""The scenario matrix on a tiny grid: aggregates agree with the rows; report and plots whole."""

from __future__ import annotations

import json

import pytest

from canspoofd.core import engine as engine
from canspoofd.data import profile_path
from canspoofd.evaluation import matrix as matrix
from canspoofd.model.profile import load_profile

PNG = b"\x89PNG\r\n\x1a\n"
KEEP = {
    ("urban", "none"),
    ("urban", "turn"),
    ("urban", "jump 30 m"),
    ("urban", "dropout 30 s"),
    ("highway", "drift 3 m/s"),
}


@pytest.fixture(scope="module")
def items():
    chosen = [
        sc for sc in matrix.scenarios(1, 150.0, quick=True) if (sc.scenario, sc.label) in KEEP
    ]
    assert len(chosen) == len(KEEP)
    return chosen


@pytest.fixture(scope="module")
def raw(items):
    return matrix.run_matrix(items, workers=1)


def test_every_drive_method_and_detector_has_a_row(raw, items):
    pairs = {(m, d) for m in engine.METHODS for d in engine.DETECTORS}
    for sc in items:
        mine = {
            (r["method"], r["detector"])
            for r in raw["runs"]
            if r["label"] == sc.label and r["scenario"] == sc.scenario
        }
        assert mine == pairs
    assert {r["label"] for r in raw["fallback"]} == {"dropout 30 s"}
    assert {r["horizon_s"] for r in raw["open_loop"]} == set(matrix.OPEN_LOOP_HORIZONS_S)
    assert all(r["attack"] == "none" for r in raw["open_loop"])


def test_aggregates_agree_with_the_rows(raw):
    summary = matrix.summarise(raw)
    for agg in summary["detection"]:
        rows = [
            r
            for r in raw["runs"]
            if (r["label"], r["scenario"], r["method"], r["detector"])
            == (agg["label"], agg["scenario"], agg["method"], agg["detector"])
        ]
        hits = [r for r in rows if r["detected"]]
        assert agg["runs"] == len(rows) and agg["detected"] == len(hits)
        assert agg["rate"] == pytest.approx(len(hits) / len(rows))
        if hits:
            assert agg["max_delay_s"] == max(r["delay_s"] for r in hits)
            assert min(r["delay_s"] for r in hits) <= agg["median_delay_s"] <= agg["max_delay_s"]
    assert not any(a["attack"] in ("none", "dropout") for a in summary["detection"])
    for fa in summary["false_alarms"]:
        rows = [
            r
            for r in raw["runs"]
            if r["method"] == fa["method"] and r["detector"] == fa["detector"]
        ]
        assert fa["all_clean_time"]["false_alarms"] == sum(r["false_alarms"] for r in rows)
        assert fa["all_clean_time"]["hours"] == pytest.approx(
            sum(r["clean_hours"] for r in rows), abs=1e-4
        )
        dropouts = [r for r in rows if r["attack"] == "dropout"]
        assert fa["dropout_drives"]["false_alarms"] == sum(r["false_alarms"] for r in dropouts)
        clean = [r for r in rows if r["attack"] == "none"]
        assert fa["clean_drives"]["hours"] == pytest.approx(
            sum(r["clean_hours"] for r in clean), abs=1e-4
        )
    for ol in summary["open_loop"]:
        errors = [
            r["error_m"]
            for r in raw["open_loop"]
            if r["method"] == ol["method"]
            and r["horizon_s"] == ol["horizon_s"]
            and ol["scenario"] in ("both", r["scenario"])
        ]
        assert ol["n"] == len(errors)
        if errors:
            assert min(errors) <= ol["median_m"] <= ol["p95_m"] <= max(errors)


def test_the_car_is_slightly_wrong_and_the_drives_make_sense(raw):
    profile = load_profile(profile_path())
    for seed in range(5):
        e = matrix.car_errors(seed, profile)
        assert abs(e["true_steering_ratio"] / profile.steering_ratio - 1.0) <= matrix.RATIO_ERROR
        assert abs(e["true_steering_offset_deg"]) <= matrix.OFFSET_ERROR_DEG
        assert abs(e["speed_scale_error"]) <= matrix.SPEED_SCALE_ERROR
    assert (
        matrix.car_errors(0, profile)
        == matrix.car_errors(0, profile)
        != matrix.car_errors(1, profile)
    )
    jump = [r for r in raw["runs"] if r["label"] == "jump 30 m"]
    assert all(r["detected"] for r in jump)  # 30 m is twice the threshold: always seen
    assert all(r["onset_s"] == matrix.ONSET_S for r in jump)
    turn = next(r for r in raw["runs"] if r["attack"] == "turn")
    assert turn["onset_s"] >= matrix.ONSET_S  # at the first intersection after the onset
    assert all(
        r["outage_s"] == pytest.approx(30.0, abs=0.5) and r["error_m"] is not None
        for r in raw["fallback"]
    )
    ten = [r["error_m"] for r in raw["open_loop"] if r["horizon_s"] == 10.0]
    sixty = [r["error_m"] for r in raw["open_loop"] if r["horizon_s"] == 60.0]
    assert max(ten) < 15.0 and sorted(sixty)[len(sixty) // 2] > sorted(ten)[len(ten) // 2]


def test_report_has_every_attack_and_plots_are_png(raw, items, tmp_path):
    from canspoofd.commands.evaluate import write_matrix_plots

    summary = matrix.summarise(raw)
    plots = write_matrix_plots(raw, items, tmp_path)
    report = matrix.markdown_report(
        raw,
        summary,
        command="canspoofd evaluate --matrix --quick",
        seeds=1,
        duration_s=150.0,
        elapsed_s=1.0,
        profile=load_profile(profile_path()),
        plots=plots,
    )
    for label in ("turn", "jump 30 m", "drift 3 m/s"):
        assert report.count(f"| {label} |") == 1 + len(engine.METHODS) * len(
            engine.DETECTORS
        )  # summary + table
    assert "| dropout 30 s |" in report and "## Open-loop reconstruction error" in report
    assert "canspoofd evaluate --matrix --quick" in report
    assert len(plots) == 3
    for name in plots:
        assert (tmp_path / name).read_bytes()[:8] == PNG


def test_two_runs_give_the_same_json_whatever_the_workers(raw, items):
    again = matrix.run_matrix(items, workers=2)
    assert json.dumps(again, sort_keys=True) == json.dumps(raw, sort_keys=True)
    assert json.dumps(matrix.summarise(again)) == json.dumps(matrix.summarise(raw))


def test_a_simulated_drive_decodes_in_memory_as_its_files_do(tmp_path):
    """The matrix decodes in memory what ``load_drive`` reads from the written files: the same
    samples and fixes, through the one decoder (``offline.replay.decode_drive``)."""
    from canspoofd.offline.replay import load_drive
    from canspoofd.sim.simulate import write_drive

    profile = load_profile(profile_path())
    sc = next(s for s in matrix.scenarios(1, 120.0) if s.label == "dropout 30 s")
    sim = matrix.simulate(matrix.sim_config(sc, profile), profile)
    in_memory = matrix.decoded(sim, profile)
    log, nmea, _ = write_drive(sim, tmp_path / "drive", command=["test"], profile_path="demo")
    from_files = load_drive(profile, log, nmea)
    assert in_memory.frames == from_files.frames == len(sim.frames)
    assert in_memory.samples == from_files.samples and len(in_memory.samples) > 10_000
    assert in_memory.fixes == from_files.fixes and len(in_memory.fixes) > 300
    assert in_memory.rejected == from_files.rejected
    assert in_memory.rejected["can_unknown_id"] > 0  # the traffic the detector ignores
