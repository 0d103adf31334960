"""Smoke tests for the vcan tier's environment itself (not the application).

They check what the application's vcan tests rely on: python-can over a real
SocketCAN vcan0, link down/up/delete/re-add, can-utils, ptys, and Unix
sockets in $TMPDIR. Run them with:

    tests/vcan/run python -m pytest -q tests/vcan

Outside tests/vcan/run (CANSPOOFD_VCAN_TIER unset) they skip, so a plain
`pytest` on a machine without vcan stays green; inside the tier a missing
vcan0 or python-can is a failure, not a skip.
"""

import os
import socket
import subprocess
import tempfile
import time

import pytest

IN_TIER = bool(os.environ.get("CANSPOOFD_VCAN_TIER"))
pytestmark = pytest.mark.skipif(not IN_TIER, reason="vcan tier only: run via tests/vcan/run")


def ip(*args):
    subprocess.run(["ip", *args], check=True)


def wait_for(pred, timeout=10.0):
    # TCG guests are slow; poll instead of sleeping a fixed time.
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.fixture
def vcan0():
    """vcan0 present and up before and after each test."""
    yield "vcan0"
    if subprocess.run(["ip", "link", "show", "vcan0"], capture_output=True).returncode:
        ip("link", "add", "dev", "vcan0", "type", "vcan")
    ip("link", "set", "vcan0", "up")


def test_python_can_roundtrip(vcan0):
    import can  # in the tier, a missing python-can is a failure

    with (
        can.Bus(interface="socketcan", channel=vcan0) as tx,
        can.Bus(interface="socketcan", channel=vcan0) as rx,
    ):
        tx.send(can.Message(arbitration_id=0x123, data=b"\x11\x22", is_extended_id=False))
        msg = rx.recv(timeout=10)
        assert msg is not None
        assert msg.arbitration_id == 0x123
        assert bytes(msg.data) == b"\x11\x22"


def test_link_down_up_delete_readd(vcan0):
    ip("link", "set", vcan0, "down")
    out = subprocess.run(["ip", "link", "show", vcan0], capture_output=True, text=True).stdout
    assert "state DOWN" in out or ",UP" not in out
    ip("link", "set", vcan0, "up")
    ip("link", "del", vcan0)
    assert subprocess.run(["ip", "link", "show", vcan0], capture_output=True).returncode != 0
    ip("link", "add", "dev", vcan0, "type", "vcan")
    ip("link", "set", vcan0, "up")
    out = subprocess.run(["ip", "link", "show", vcan0], capture_output=True, text=True).stdout
    assert "UP" in out


def test_cansend_seen_by_candump(vcan0):
    dump = subprocess.Popen(["candump", "-n", "1", vcan0], stdout=subprocess.PIPE, text=True)
    try:
        # candump needs a moment to bind; resend until it has seen a frame.
        deadline = time.monotonic() + 20
        while dump.poll() is None and time.monotonic() < deadline:
            subprocess.run(["cansend", vcan0, "123#11"], check=True)
            time.sleep(0.2)
        out, _ = dump.communicate(timeout=5)
    finally:
        if dump.poll() is None:
            dump.kill()
    assert dump.returncode == 0
    assert "123" in out and "11" in out


def test_pty():
    master, slave = os.openpty()
    try:
        os.write(slave, b"ping\n")
        assert os.read(master, 100).startswith(b"ping")
        assert os.ttyname(slave).startswith("/dev/pts/")
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("where", [None, "/run"])
def test_unix_socket(where):
    with tempfile.TemporaryDirectory(dir=where) as d:
        path = os.path.join(d, "s.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(path)
        srv.listen(1)
        cli = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        cli.connect(path)
        conn, _ = srv.accept()
        cli.sendall(b"hello")
        assert conn.recv(5) == b"hello"
        for s in (conn, cli, srv):
            s.close()


def test_daemon_process_and_signals(tmp_path):
    # A detached child in its own session, like the daemon under test.
    p = subprocess.Popen(["sleep", "60"], start_new_session=True)
    try:
        assert wait_for(lambda: os.path.exists(f"/proc/{p.pid}"))
    finally:
        p.terminate()
        assert p.wait(timeout=10) != 0
