"""The real drives in ../shared/data (skipped when absent): no false alarm, and the paper's
attack on real turns; and where the real-data folder may come from."""

from __future__ import annotations

import pytest

from canspoofd.evaluation.real_drives import real_cases
from canspoofd.evaluation.scoring import PAPER, dropout_fallback, evaluate_case
from conftest import SHARED_DATA, require_shared_data


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    require_shared_data()
    return {c.name: c for c in real_cases(SHARED_DATA, tmp_path_factory.mktemp("real"))}


CLEAN = [
    "comma2k19_rav4_highway",
    "openxc_ford_dearborn",
    "openxc_ford_dearborn_calibrated_in_sample",
]


def shipped_ford_turns(cases):
    return [
        c
        for c in cases.values()
        if c.attack == "turn" and c.group.startswith("openxc_ford_dearborn:")
    ]


@pytest.mark.parametrize("method", ["kinematic", "regression"])
@pytest.mark.parametrize("name", CLEAN)
def test_clean_real_drive_raises_no_alarm(cases, name, method):
    result, _, _ = evaluate_case(cases[name], method)
    assert result.false_alarms == 0
    assert result.fixes > 100
    # Both drives re-anchor well inside the paper's reported mean errors.
    assert result.mean_error_m < PAPER[method]["mean_m"]


@pytest.mark.parametrize("method", ["kinematic", "regression"])
@pytest.mark.parametrize("name", CLEAN)
def test_clean_real_drive_raises_no_alarm_under_consistency(cases, name, method):
    result, engine, _ = evaluate_case(cases[name], method, "consistency")
    assert result.false_alarms == 0
    assert engine.counts["fixes_tested"] > 150


def test_consistency_sees_the_paper_attack_on_every_real_ford_turn_within_10_s(cases):
    results = [evaluate_case(c, "kinematic", "consistency")[0] for c in shipped_ford_turns(cases)]
    assert len(results) == 5 and all(r.detected and r.false_alarms == 0 for r in results)
    # Measured 4-7 s (docs/results.md); the paper: 15-18 s.
    assert max(r.detection_delay_s for r in results) <= 10.0


def test_rav4_fallback_after_30_s_dropouts_beats_the_paper_reconstruction(cases):
    ekf = dropout_fallback(cases["comma2k19_rav4_highway"], "kinematic", "consistency")
    paper = dropout_fallback(cases["comma2k19_rav4_highway"], "kinematic", "paper")
    assert len(ekf.errors_m) == len(paper.errors_m) == 3
    # A naive dead reckoning gives 6.1 m.
    assert sum(ekf.errors_m) / 3 <= 4.0 < sum(paper.errors_m) / 3


@pytest.mark.parametrize("method", ["kinematic", "regression"])
def test_paper_attack_on_every_real_ford_turn_is_detected(cases, method):
    attacked = shipped_ford_turns(cases)
    assert len(attacked) == 5  # the Dearborn drive's turns, away from its first 20 s and last 30 s
    results = [evaluate_case(c, method)[0] for c in attacked]
    assert all(r.false_alarms == 0 for r in results)
    assert all(r.detected for r in results), [r.case for r in results if not r.detected]
    # The paper: 18 s (Method I) and 15 s (Method II) to detect; no turn here is slower.
    assert max(r.detection_delay_s for r in results) <= PAPER[method]["delay_s"]


def test_rav4_speeds_and_error(cases):
    drive = cases["comma2k19_rav4_highway"].drive
    speeds_kmh = [s.speed_mps * 3.6 for s in drive.samples if hasattr(s, "speed_mps")]
    assert 28 < min(speeds_kmh) < 31 and 71 < max(speeds_kmh) < 75
    result, _, _ = evaluate_case(cases["comma2k19_rav4_highway"], "kinematic")
    assert result.max_error_m < 5.0


def test_each_ford_half_is_also_run_with_figures_estimated_on_the_other(cases):
    """Out of sample: the shipped figures saw the whole drive, these saw only the other half."""
    from canspoofd.learn.noise_estimation import FIGURES

    shipped = cases["openxc_ford_dearborn"]
    for tested, other in (("first", "second"), ("second", "first")):
        case = cases[f"openxc_ford_dearborn_{tested}_half_noise_from_{other}"]
        assert 80 <= len(case.drive.fixes) <= len(shipped.drive.fixes) / 2 + 1
        assert any(
            getattr(case.profile.estimator, k) != getattr(shipped.profile.estimator, k)
            for k in FIGURES
        )
        assert case.profile.steering_ratio == shipped.profile.steering_ratio  # the car as shipped


def test_real_data_comes_only_from_the_option_or_the_environment(tmp_path):
    from canspoofd.errors import CanspoofdError
    from canspoofd.evaluation.real_drives import REAL_DATA_ENV, real_data_dir

    other = tmp_path / "other"
    other.mkdir()
    assert real_data_dir(None, environ={}) is None
    assert real_cases(None, tmp_path) == []
    assert real_data_dir(None, environ={REAL_DATA_ENV: str(tmp_path)}) == tmp_path
    assert real_data_dir(other, environ={REAL_DATA_ENV: str(tmp_path)}) == other  # option first
    with pytest.raises(CanspoofdError, match=r"real-data folder .*nope \(from --real-data\)"):
        real_data_dir(tmp_path / "nope", environ={})
    with pytest.raises(CanspoofdError, match=rf"\(from \${REAL_DATA_ENV}\) does not exist"):
        real_data_dir(None, environ={REAL_DATA_ENV: str(tmp_path / "nope")})
    messages: list[str] = []
    assert real_cases(other, tmp_path, log=messages.append) == []  # a folder without drives
    assert messages == [f"real drives not found under {other}: evaluating the fixtures only"]
