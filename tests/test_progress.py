"""Progress bars (commands.progress): tqdm on a terminal's stderr, nothing in a pipe.

Each converted command is run twice as a user runs it: with stderr a pipe (a CI log, journald),
where no bar character may appear, and with stderr a pty, where tqdm's bar must; stdout (the
events, the table) is the same both ways.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading

import pytest

from canspoofd.commands.progress import Progress, counter, log_stream, staged
from conftest import FIXTURES, PROFILES, REPO

# What a tqdm bar draws: a carriage return, and the percentage beside the bar.
BAR = "%|"


def _run(args: list[str], *, cwd, tty: bool) -> tuple[str, str]:
    """``python -m canspoofd ARGS``: its stdout, and its stderr from a pipe or from a pty."""
    command = [sys.executable, "-m", "canspoofd", *args]
    if not tty:
        done = subprocess.run(command, capture_output=True, text=True, cwd=cwd, timeout=300)
        assert done.returncode == 0, done.stderr
        return done.stdout, done.stderr
    master, slave = os.openpty()
    chunks: list[bytes] = []

    def pump() -> None:  # read as it comes: a full pty would block the command
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every writer has closed the slave
                return
            if not chunk:
                return
            chunks.append(chunk)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=slave, cwd=cwd) as proc:
            os.close(slave)
            stdout = proc.stdout.read().decode()
            status = proc.wait(timeout=300)
        reader.join(timeout=30)
    finally:
        os.close(master)
    stderr = b"".join(chunks).decode(errors="replace")
    assert status == 0, stderr
    return stdout, stderr


def _no_bar(stderr: str) -> None:
    assert "\r" not in stderr and BAR not in stderr and "it/s" not in stderr


def _simulated(tmp_path, duration_s: int = 20) -> tuple[str, str]:
    out = tmp_path / "drive"
    done = subprocess.run(
        [
            *(sys.executable, "-m", "canspoofd", "simulate", "--out", str(out)),
            *("--duration", str(duration_s), "--attack", "jump", "--attack-start", "10"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return f"{out}.log", f"{out}.nmea"


def test_replay_draws_its_bar_in_seconds_of_drive_only_on_a_terminal(tmp_path):
    can_log, nmea = _simulated(tmp_path)
    args = ["replay", "--can", can_log, "--gps", nmea, "--profile", str(PROFILES / "demo.toml")]
    piped_out, piped_err = _run(args, cwd=REPO, tty=False)
    tty_out, tty_err = _run(args, cwd=REPO, tty=True)
    _no_bar(piped_err)
    assert "summary" in piped_err  # the log is as it was, the bar alone is gone
    assert BAR in tty_err and "/20 s of drive" in tty_err
    assert tty_out == piped_out
    events = [json.loads(line) for line in tty_out.splitlines()]
    assert events[0]["event"] == "started" and events[-1]["event"] == "summary"
    assert any(e["event"] == "spoofing_detected" for e in events)
    # The summary's log line is whole on the terminal: the bar is cleared before it, not cut in.
    (text,) = [part for part in tty_err.replace("\n", "\r").split("\r") if "summary" in part]
    assert text[:4].isdigit() and "[info" in text and BAR not in text
    assert f"frames={events[-1]['counts']['frames']}" in text


def test_replay_quiet_draws_no_bar_even_on_a_terminal(tmp_path):
    can_log, nmea = _simulated(tmp_path)
    args = ["replay", "--can", can_log, "--gps", nmea, "--profile", str(PROFILES / "demo.toml")]
    _, stderr = _run([*args, "--quiet"], cwd=REPO, tty=True)
    assert BAR not in stderr and "\r" not in stderr.replace("\r\n", "\n")


def test_simulate_draws_its_bar_in_seconds_simulated_only_on_a_terminal(tmp_path):
    args = ["simulate", "--out", "d", "--duration", "30", "--seed", "3"]
    (tmp_path / "pipe").mkdir()
    (tmp_path / "tty").mkdir()
    piped_out, piped_err = _run(args, cwd=tmp_path / "pipe", tty=False)
    tty_out, tty_err = _run(args, cwd=tmp_path / "tty", tty=True)
    _no_bar(piped_err)
    assert piped_err == ""
    assert BAR in tty_err and "/30 s simulated" in tty_err and "encoding CAN frames" in tty_err
    assert tty_out == piped_out and tty_out.startswith("wrote d.log")
    for name in ("d.log", "d.nmea", "d.json"):
        assert (tmp_path / "tty" / name).read_bytes() == (tmp_path / "pipe" / name).read_bytes()


@pytest.mark.slow
def test_evaluate_draws_its_bar_in_runs_only_on_a_terminal(tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    for suffix in (".log", ".nmea", ".json"):
        (one / f"attack_jump{suffix}").write_bytes((FIXTURES / f"attack_jump{suffix}").read_bytes())
    (tmp_path / "dbc").symlink_to(PROFILES)  # the fixture names dbc/demo.toml beside its folder
    args = ["evaluate", "--no-plots", "--fixtures-dir", "one", "--out"]
    piped_out, piped_err = _run([*args, "pipe"], cwd=tmp_path, tty=False)
    tty_out, tty_err = _run([*args, "tty"], cwd=tmp_path, tty=True)
    _no_bar(piped_err)
    assert piped_err.strip() == "wrote pipe/results.md, pipe/results.json"
    assert BAR in tty_err and "4/4" in tty_err and "attack_jump, regression" in tty_err
    assert tty_out == piped_out and tty_out.count("| attack_jump |") == 4


class _Terminal(io.StringIO):
    """A terminal to tqdm (isatty), whose text the test reads back."""

    def isatty(self) -> bool:
        return True


def test_off_a_terminal_there_is_no_bar_and_the_log_stream_is_the_stream_itself():
    pipe = io.StringIO()
    with Progress("x", total=10, unit="s", stream=pipe) as bar:
        bar.to(5)
        bar.advance(2, postfix="seven")
        bar.stage("next", 10)
    assert not bar.enabled and pipe.getvalue() == ""
    assert log_stream(pipe) is pipe


def test_counter_and_staged_move_the_bar_to_what_they_are_told():
    screen = _Terminal()
    with Progress("runs", total=None, unit="run", stream=screen) as bar:
        count = counter(bar)
        count(3, 8, "rav4 drive 2")
        bar._bar.refresh()
        assert "3/8" in screen.getvalue() and "rav4 drive 2" in screen.getvalue()
        count(9, 8, "past the end")  # kept within the total
        assert bar._bar.n == 8
    screen = _Terminal()
    with Progress("sim", total=60, unit="s", stream=screen) as bar:
        say = staged(bar, 60.0)
        say("driving", 30.0)
        say("encoding", 0.0)
        bar._bar.refresh()
        assert bar._bar.n == 0 and "encoding:   0%" in screen.getvalue()
    assert screen.getvalue().endswith("\r")  # the bar erased itself at the end


def test_a_log_line_written_while_a_bar_is_drawn_is_never_cut_by_it():
    import structlog

    from canspoofd.log import configure, get_logger

    screen = _Terminal()
    configure(json=True, stream=log_stream(screen))
    log = get_logger("test")
    with Progress("replay", total=100, unit="s", stream=screen) as bar:
        for step in range(5):
            bar.to(step * 20)
            bar._bar.refresh()
            log.info("line", step=step)
    structlog.reset_defaults()
    # Every log line is whole JSON after the bar's last carriage return on its line.
    lines = [line.rsplit("\r", 1)[-1] for line in screen.getvalue().split("\n")[:-1]]
    assert [json.loads(line)["step"] for line in lines] == [0, 1, 2, 3, 4]
    assert BAR in screen.getvalue()


def test_the_daemon_and_the_cli_never_import_tqdm():
    code = "import sys; import canspoofd.cli, canspoofd.live.daemon; print('tqdm' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_the_replay_bar_total_is_the_span_of_an_uncompressed_candump_log(tmp_path):
    import gzip

    from canspoofd.sources.logs import candump_span

    log = tmp_path / "a.log"
    log.write_text(
        "garbage before the first frame\n(100.5) can0 123#00\n"
        + "(101.0) can0 123#01\n" * 2000
        + "(160.25) can0 123#02\nnot a frame at the end\n"
    )
    assert candump_span(log) == (100.5, 160.25)
    packed = tmp_path / "a.log.gz"
    packed.write_bytes(gzip.compress(log.read_bytes()))
    assert candump_span(packed) is None  # no end to seek to: a bar without total
    (tmp_path / "b.log").write_text("no frames here\n")
    assert candump_span(tmp_path / "b.log") is None
    assert candump_span(tmp_path / "missing.log") is None


@pytest.mark.slow
def test_calibrate_draws_its_bar_in_noise_replays_only_on_a_terminal(tmp_path):
    can_log, nmea = _simulated(tmp_path, duration_s=60)
    args = ["calibrate", "--can", can_log, "--gps", nmea, "--profile", str(PROFILES / "demo.toml")]
    (tmp_path / "pipe").mkdir()
    (tmp_path / "tty").mkdir()
    piped_out, piped_err = _run(
        [*args, "--noise-only", "--out", "p.toml"], cwd=tmp_path / "pipe", tty=False
    )
    tty_out, tty_err = _run(
        [*args, "--noise-only", "--out", "p.toml"], cwd=tmp_path / "tty", tty=True
    )
    _no_bar(piped_err)
    assert piped_err == ""  # the lines every 10 replays are gone
    assert "replays of the drive for the noise figures" in tty_err and "replay/s" in tty_err
    assert tty_out == piped_out and tty_out.rstrip().endswith("wrote p.toml")
    assert (tmp_path / "tty" / "p.toml").read_text() == (tmp_path / "pipe" / "p.toml").read_text()
