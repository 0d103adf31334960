"""The wheel as a user installs it: built from the checkout, installed into a fresh venv (no
system site-packages, without the ``plot`` extra), every command run from a folder outside the
checkout, so only what the wheel carries can be found."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from conftest import FIXTURES, REPO

pytestmark = pytest.mark.slow

SUBCOMMANDS = ("replay", "simulate", "calibrate", "commission", "evaluate", "demo", "encode-openxc")


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bin/ folder of a fresh venv with the wheel (and its dependencies from the index)."""
    root = tmp_path_factory.mktemp("wheel")
    pip = [sys.executable, "-m", "pip"]
    subprocess.run(
        [*pip, "wheel", str(REPO), "--no-deps", "--quiet", "--wheel-dir", str(root / "dist")],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = (root / "dist").glob("canspoofd-*.whl")
    venv.create(root / "venv", with_pip=True, system_site_packages=False)
    bin_dir = root / "venv" / "bin"
    subprocess.run(
        [bin_dir / "python", "-m", "pip", "install", "--quiet", str(wheel)],
        check=True,
        capture_output=True,
        timeout=900,
    )
    return bin_dir


def run(
    bin_dir: Path, cwd: Path, *args: str, timeout: float = 600
) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("CANSPOOFD_", "PYTHON"))}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run(
        [str(bin_dir / "canspoofd"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_the_venv_is_fresh_and_imports_the_installed_package(installed: Path, tmp_path: Path):
    done = subprocess.run(
        [
            str(installed / "python"),
            "-c",
            "import sys, canspoofd, importlib.util as u; "
            "print(canspoofd.__file__); print(u.find_spec('matplotlib') is None); "
            "print(sys.flags.no_site, sys.prefix != sys.base_prefix)",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    where, no_matplotlib, flags = done.stdout.splitlines()
    assert Path(where).is_relative_to(installed.parent) and not Path(where).is_relative_to(REPO)
    assert no_matplotlib == "True" and flags == "0 True"


def test_the_wheel_ships_the_event_schema_as_the_dataclasses_make_it(
    installed: Path, tmp_path: Path
):
    done = subprocess.run(
        [
            str(installed / "python"),
            "-c",
            "from canspoofd.model.schema import render, schema_path; "
            "print(schema_path()); print(schema_path().read_text() == render())",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    where, same = done.stdout.splitlines()
    assert Path(where).is_relative_to(installed.parent) and same == "True"


def test_demo_runs_from_any_folder_and_skips_the_plot_without_matplotlib(
    installed: Path, tmp_path: Path
):
    done = run(installed, tmp_path, "demo")
    assert done.returncode == 0, done.stderr
    assert re.search(r"detected \d+\.\d s after the attack began", done.stdout), done.stdout
    assert "spoofing" in done.stdout.lower()
    assert "pip install 'canspoofd[plot]'" in done.stderr
    assert not (tmp_path / "out").exists()  # no plot, and nothing half-written


def test_simulate_without_a_profile_uses_the_bundled_demo_car(installed: Path, tmp_path: Path):
    done = run(installed, tmp_path, "simulate", "--out", "drive", "--duration", "20")
    assert done.returncode == 0, done.stderr
    meta = json.loads((tmp_path / "drive.json").read_text())
    assert Path(meta["profile"]).name == "demo.toml"
    assert Path(meta["profile"]).is_relative_to(installed.parent)
    assert (tmp_path / "drive.log").stat().st_size > 10_000
    assert (tmp_path / "drive.nmea").read_text().count("RMC") >= 20 * 5


def test_evaluate_the_bundled_fixtures(installed: Path, tmp_path: Path):
    done = run(installed, tmp_path, "evaluate", "--no-plots", "--out", "results")
    assert done.returncode == 0, done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith("| ")]
    names = {f.stem for f in FIXTURES.glob("*.json")}
    assert {row.split(" | ")[0].removeprefix("| ") for row in rows} >= names
    assert len(rows) == 1 + 2 + 4 * len(names)  # header, the paper's two, 2 methods x 2 detectors
    assert (tmp_path / "results" / "results.md").exists()


def test_evaluate_with_plots_but_no_matplotlib_warns_and_still_scores(
    installed: Path, tmp_path: Path
):
    one = tmp_path / "one"
    one.mkdir()
    for suffix in (".log", ".nmea", ".json"):
        shutil.copy(FIXTURES / f"attack_jump{suffix}", one)
    # The fixture names its profile as dbc/demo.toml beside its folder: give it one.
    shutil.copytree(REPO / "dbc", tmp_path / "dbc")
    done = run(installed, tmp_path, "evaluate", "--fixtures-dir", "one", "--out", "results")
    assert done.returncode == 0, done.stderr
    assert "pip install 'canspoofd[plot]'" in done.stderr
    assert "| attack_jump |" in done.stdout
    assert not (tmp_path / "results" / "plots").exists()


def test_evaluate_of_nothing_is_an_error_that_says_what_to_pass(installed: Path, tmp_path: Path):
    (tmp_path / "empty").mkdir()
    done = run(installed, tmp_path, "evaluate", "--no-plots", "--fixtures-dir", "empty")
    assert done.returncode == 2
    assert "nothing to evaluate" in done.stderr
    assert "--fixtures-dir" in done.stderr and "--real-data" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", [None, *SUBCOMMANDS])
def test_help_of_every_command(installed: Path, tmp_path: Path, command: str | None):
    done = run(installed, tmp_path, *([command] if command else []), "--help", timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: canspoofd")
    assert done.stderr == ""
