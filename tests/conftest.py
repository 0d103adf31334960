"""Shared test helpers: repository paths and the real-data folder (skipped when absent).

Also the tiers. A test is ``slow`` when it is marked so in its module, or listed in ``SLOW``
below (for modules that leave the choice to the tiers). ``make test-fast`` runs
``-m "not slow" --every-module``: the second option fails the run, naming the module, unless the
tests imported every module of the package (``sys.modules`` at the session's end, of every
xdist worker), so the fast tier cannot silently stop touching a part of the code.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROFILES = REPO / "dbc"
FIXTURES = REPO / "vcan_fixtures"
SHARED_DATA = REPO.parent / "shared" / "data"
RAV4 = SHARED_DATA / "real" / "comma2k19_rav4_highway"
FORD = SHARED_DATA / "real" / "openxc_ford_dearborn"
IDF = SHARED_DATA / "real" / "idf_nl_commute"


@pytest.fixture(autouse=True)
def _structlog_back_to_its_defaults():
    """A command run in-process points the log at that test's captured stderr, which pytest closes
    after the test: the next test on the worker would log into a closed file."""
    yield
    import structlog

    structlog.reset_defaults()


def require_shared_data() -> None:
    """Skip the calling test when ../shared/data is not beside the checkout (a user's clone)."""
    if not (RAV4 / "can0.log").exists():
        pytest.skip(f"real drives not found at {SHARED_DATA} (only in the development workspace)")


def services_required() -> bool:
    """In CI (``CI=true``, or ``CANSPOOFD_REQUIRE_SERVICES=1`` as .ci/run sets) a real component
    a test needs must be there: its absence fails the test instead of skipping it."""
    return os.environ.get("CI", "").lower() == "true" or (
        os.environ.get("CANSPOOFD_REQUIRE_SERVICES") == "1"
    )


def service_binary(name: str, package: str | None = None) -> str:
    """The path of a real service's binary (gpsd, mosquitto); skip without it, fail in CI."""
    found = shutil.which(name) or next(
        (str(p) for p in (Path("/usr/sbin") / name, Path("/usr/bin") / name) if p.exists()), None
    )
    if found is None:
        message = f"{name} is not installed (Debian: apt-get install {package or name})"
        if services_required():
            pytest.fail(f"{message}, and CI requires it (.ci/run installs it)")
        pytest.skip(message)
    return found


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture
def demo_profile():
    from canspoofd.model.profile import load_profile

    return load_profile(PROFILES / "demo.toml")


async def wait_for(predicate, timeout_s: float = 10.0, what: str = "condition") -> None:
    """Poll a condition from a coroutine: tests wait on state, never on fixed sleeps."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


# -- tiers -----------------------------------------------------------------------------------------

# Tests of other modules that belong to the slow tier, as "file::function" (every parametrization)
# or "file::function[id]" (one). Each is a long replay, an estimation or a process whose module
# the fast tier still runs in a cheaper test.
CONSISTENCY_ATTACKS = (
    "attack_delay",
    "attack_drift",
    "attack_freeze",
    "attack_jump",
    "attack_turn",
)
FAST_CONSISTENCY = {
    ("attack_jump", "kinematic"),
    ("attack_turn", "kinematic"),
    ("clean_urban", "kinematic"),
}
SLOW = frozenset(
    {
        # Calibration with noise estimation in a process (learn.calibration: test_calibration).
        "test_cli.py::test_calibrate_writes_a_profile_that_loads",
        # The whole matrix of drives, methods and detectors (the module's fixture builds it).
        "test_matrix.py::test_every_drive_method_and_detector_has_a_row",
        "test_matrix.py::test_aggregates_agree_with_the_rows",
        "test_matrix.py::test_the_car_is_slightly_wrong_and_the_drives_make_sense",
        "test_matrix.py::test_report_has_every_attack_and_plots_are_png",
        "test_matrix.py::test_two_runs_give_the_same_json_whatever_the_workers",
        # Replays of the real drives (../shared/data).
        "test_real_drives.py::test_clean_real_drive_raises_no_alarm",
        "test_real_drives.py::test_clean_real_drive_raises_no_alarm_under_consistency",
        "test_real_drives.py::test_consistency_sees_the_paper_attack_on_every_real_ford_turn_within_10_s",
        "test_real_drives.py::test_rav4_fallback_after_30_s_dropouts_beats_the_paper_reconstruction",
        "test_real_drives.py::test_paper_attack_on_every_real_ford_turn_is_detected",
        "test_real_drives.py::test_rav4_speeds_and_error",
        "test_real_drives.py::test_each_ford_half_is_also_run_with_figures_estimated_on_the_other",
        # The consistency detector's replays of the bundled drives: the fast tier keeps three (an
        # attack at once, the turn, a clean drive, on Method I, the default) and the paper's
        # detector on every drive and method, golden files included.
        *(
            f"test_replay_golden.py::{test}[{name}-{method}{detector}]"
            for name in CONSISTENCY_ATTACKS
            for method in ("kinematic", "regression")
            if (name, method) not in FAST_CONSISTENCY
            for test, detector in (
                ("test_consistency_detector_meets_the_targets", ""),
                ("test_alert_events_match_the_golden_file", "-consistency"),
            )
        ),
        *(
            f"test_replay_golden.py::{test}[{name}-{method}-consistency]"
            for name in ("clean_urban", "clean_highway", "dropout_30s")
            for method in ("kinematic", "regression")
            if (name, method) not in FAST_CONSISTENCY
            for test in (
                "test_clean_drive_raises_no_alarm",
                "test_alert_events_match_the_golden_file",
            )
        ),
        "test_replay_golden.py::test_dropout_is_lost_and_restored_with_reconstructed_positions[consistency]",
        # A non-finite fix: the fast tier keeps NaN in every field; the infinities are slow.
        *(
            f"test_engine.py::test_a_non_finite_fix_is_refused_at_the_door_and_detection_goes_on"
            f"[{value}-{field}]"
            for value in ("inf", "-inf")
            for field in ("lat_deg", "speed_mps", "course_deg", "hdop", "utc_time")
        ),
        # Hostile input the fast tier meets in test_adversarial's cases (a day-ahead RMC in replay,
        # forged CAN stamps that confirm each other, a live time push of a day) and in the other
        # property tests of NMEA parsing.
        "test_nmea_file.py::test_one_rmc_a_day_ahead_costs_a_replay_one_fix_not_the_drive",
        "test_engine.py::test_forged_can_stamps_that_confirm_each_other_cost_a_quarter_second_not_the_drive",
        "test_engine.py::test_a_live_time_push_of_a_day_is_seen_at_once_and_breaks_nothing",
        "test_nmea_properties.py::test_sentences_with_arbitrary_field_values_give_only_finite_in_range_fixes",
        # Processes whose commands the fast tier runs in another test (replay, evaluate, demo).
        "test_cli.py::test_replay_to_stdout_is_deterministic",
        "test_cli.py::test_evaluate_with_plots_without_matplotlib_warns_and_scores",
        "test_cli.py::test_demo_without_matplotlib_warns_first_then_prints_the_alerts",
    }
)

# Modules no test can import in-process, and the test that runs them.
RUN_AS_A_PROCESS = {
    "canspoofd.__main__": "test_cli runs `python -m canspoofd` (importing it runs the CLI)",
}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--every-module",
        action="store_true",
        help="fail unless the tests imported every module of src/canspoofd (the fast tier's proof)",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    found: set[str] = set()
    for item in items:
        keys = {f"{item.path.name}::{item.name}"}
        keys.add(f"{item.path.name}::{getattr(item, 'originalname', item.name)}")
        if keys & SLOW:
            item.add_marker(pytest.mark.slow)
            found |= keys & SLOW
    if config.pluginmanager.hasplugin("xdist"):
        for item in items:
            group = xdist_group(item)
            if group is not None:
                item.add_marker(pytest.mark.xdist_group(group))
    collected_files = {item.path.name for item in items}
    stale = sorted(k for k in SLOW - found if k.split("::")[0] in collected_files)
    if stale:
        reporter = config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(f"conftest.SLOW names tests that are not there: {stale}", red=True)


# Modules whose tests share what one process computed (functools caches of warmed engines).
SHARE_A_PROCESS = frozenset({"test_adversarial.py"})


def xdist_group(item: pytest.Item) -> str | None:
    """The worker group of a test under ``--dist loadgroup``: tests that share a computation run
    in one worker, so it is done once; the rest go wherever a worker is free."""
    params = getattr(getattr(item, "callspec", None), "params", {})
    if item.path.name == "test_replay_golden.py" and "name" in params:
        # The module's replays are cached by drive, method and detector.
        default = "consistency" if "consistency" in getattr(item, "originalname", "") else "paper"
        return f"golden-{params['name']}-{params['method']}-{params.get('detector', default)}"
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs.values() if info is not None else ()
    if item.path.name in SHARE_A_PROCESS or any(d[-1].scope == "module" for d in defs):
        return item.path.name
    return None


def package_modules() -> list[str]:
    """Every module of the installed canspoofd, by its source files."""
    import canspoofd

    root = Path(canspoofd.__file__).parent
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = ("canspoofd", *path.relative_to(root).with_suffix("").parts)
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def _ours(modules: Iterable[str]) -> set[str]:
    return {m for m in modules if m == "canspoofd" or m.startswith("canspoofd.")}


_imported_by_workers: set[str] = set()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: object, error: object) -> None:  # xdist, on the controller
    output = getattr(node, "workeroutput", {})
    _imported_by_workers.update(output.get("canspoofd_modules", ()))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    config = session.config
    worker_output = getattr(config, "workeroutput", None)
    if worker_output is not None:  # an xdist worker: hand what it imported to the controller
        worker_output["canspoofd_modules"] = sorted(_ours(sys.modules))
        return
    if not config.getoption("--every-module") or exitstatus not in (0, 1):
        return
    imported = _ours(sys.modules) | _imported_by_workers
    missing = [m for m in package_modules() if m not in imported and m not in RUN_AS_A_PROCESS]
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write("\n")
    if missing:
        if reporter is not None:
            reporter.write_line(
                f"--every-module: no test imported {', '.join(missing)}", red=True, bold=True
            )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
    elif reporter is not None:
        reporter.write_line(
            f"--every-module: the tests imported all {len(package_modules())} modules"
        )
