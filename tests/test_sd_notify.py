"""sd_notify over AF_UNIX datagrams: paths, abstract names, no-op when unset, watchdog env."""

from __future__ import annotations

import os
import socket
import uuid

from canspoofd.live.sdnotify import SdNotifier, watchdog_usec


def recv_all(sock: socket.socket) -> list[str]:
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_path_socket(tmp_path):
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        notifier = SdNotifier.from_env({"NOTIFY_SOCKET": str(path)})
        assert notifier.enabled
        assert notifier.ready("starting")
        assert notifier.watchdog()
        assert notifier.stopping()
        notifier.close()
        assert recv_all(sock) == ["READY=1\nSTATUS=starting", "WATCHDOG=1", "STOPPING=1"]


def test_abstract_socket():
    name = f"canspoofd-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        notifier = SdNotifier.from_env({"NOTIFY_SOCKET": "@" + name})
        assert notifier.status("x=1")
        assert recv_all(sock) == ["STATUS=x=1"]


def test_unset_is_a_no_op():
    notifier = SdNotifier.from_env({})
    assert not notifier.enabled
    assert notifier.ready() is False and notifier.watchdog() is False
    assert notifier.watchdog_interval_s is None


def test_gone_manager_does_not_raise(tmp_path):
    notifier = SdNotifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    assert notifier.notify("READY=1") is False
    assert notifier.failures == 1


def test_watchdog_env():
    assert watchdog_usec({"WATCHDOG_USEC": "20000000"}) == 20_000_000
    assert (
        watchdog_usec({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": str(os.getpid())}) == 20_000_000
    )
    assert watchdog_usec({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_usec({"WATCHDOG_USEC": "junk"}) is None
    assert SdNotifier.from_env({"WATCHDOG_USEC": "4000000"}).watchdog_interval_s == 2.0
