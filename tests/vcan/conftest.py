"""Fixtures for the vcan tier's daemon tests; the machinery is in daemon_harness.py."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from daemon_harness import FIGURES, IFACE, DaemonProcess, Drive, Playback, PtyGps, restore_link


def pytest_terminal_summary(terminalreporter):
    """The daemon tests' figures (throughput, delays, timings) in a passing run's summary too."""
    if FIGURES:
        terminalreporter.section("vcan daemon figures")
        for line in FIGURES:
            terminalreporter.write_line(line)


# -- fixtures -------------------------------------------------------------------------------------


@pytest.fixture
def vcan_link():
    """vcan0 present and up after the test, whatever the test did to it."""
    restore_link()
    yield IFACE
    restore_link()


@pytest.fixture
def workdir():
    # Unix sockets must live on a local filesystem: in the VM $TMPDIR is tmpfs (the rest is 9p).
    # A short path, too (108-byte limit on socket paths).
    path = Path(tempfile.mkdtemp(prefix="csd-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def pty_gps(workdir):
    gps = PtyGps(workdir / "gps")
    yield gps
    gps.close()


@pytest.fixture
def daemon(workdir, pty_gps):
    """A factory: ``daemon(*extra_args, watchdog_usec=...)`` starts one and waits for READY=1."""
    started: list[DaemonProcess] = []

    def start(*args: str, watchdog_usec: int | None = None) -> DaemonProcess:
        proc = DaemonProcess(workdir, pty_gps, list(args), watchdog_usec=watchdog_usec)
        started.append(proc)
        proc.wait_ready()
        return proc

    yield start
    for proc in started:
        proc.cleanup()


@pytest.fixture
def playback(pty_gps):
    """A factory: ``playback(drive)``; everything it started is stopped afterwards."""
    made: list[Playback] = []

    def make(drive: Drive) -> Playback:
        pb = Playback(drive, pty_gps)
        made.append(pb)
        return pb

    yield make
    for pb in made:
        pb.stop()
