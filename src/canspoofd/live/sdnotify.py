"""sd_notify(3) without libsystemd: one AF_UNIX datagram per message to $NOTIFY_SOCKET.

The protocol is small and stable (newline-separated VAR=value in one
datagram), so a dependency would buy nothing. Outside systemd NOTIFY_SOCKET
is unset and every call is a no-op.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping

# How long READY=1 / STOPPING=1 may wait for room in the manager's queue.
IMPORTANT_WAIT_S = 0.5


class SdNotifier:
    """Talks to the service manager; never raises: a lost notification must not stop detection."""

    def __init__(self, address: str | None, *, watchdog_usec: int | None = None) -> None:
        self._address = _socket_address(address) if address else None
        self.watchdog_usec = watchdog_usec
        self._sock: socket.socket | None = None
        self.failures = 0
        if self._address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> SdNotifier:
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET") or None, watchdog_usec=watchdog_usec(env))

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1: half the manager's timeout (sd_watchdog_enabled(3))."""
        return None if not self.watchdog_usec else self.watchdog_usec / 2e6

    def notify(self, *fields: str, wait_s: float = 0.0) -> bool:
        """Send one datagram; with ``wait_s`` 0 it is dropped if the manager's queue is full.

        The kernel queues only a few datagrams per receiver (net.unix.max_dgram_qlen, 10),
        so a busy manager can refuse one. Periodic STATUS/WATCHDOG must never stall the
        event loop and the next one will do; READY and STOPPING wait up to ``wait_s``.
        """
        if self._sock is None or self._address is None:
            return False
        try:
            self._sock.settimeout(wait_s if wait_s > 0 else 0.0)
            self._sock.sendto("\n".join(fields).encode(), self._address)
        except OSError:
            self.failures += 1
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(
            "READY=1", *((f"STATUS={status}",) if status else ()), wait_s=IMPORTANT_WAIT_S
        )

    def status(self, status: str) -> bool:
        return self.notify(f"STATUS={status}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(
            "STOPPING=1", *((f"STATUS={status}",) if status else ()), wait_s=IMPORTANT_WAIT_S
        )

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _socket_address(address: str) -> str | bytes:
    # '@name' is a Linux abstract socket: the kernel name starts with a NUL byte.
    if address.startswith("@"):
        return b"\0" + address[1:].encode()
    return address


def watchdog_usec(environ: Mapping[str, str]) -> int | None:
    """$WATCHDOG_USEC if it is meant for this process (sd_watchdog_enabled semantics)."""
    raw = environ.get("WATCHDOG_USEC")
    if not raw:
        return None
    pid = environ.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None  # set for our parent (a wrapper); not ours to feed
    try:
        usec = int(raw)
    except ValueError:
        return None
    return usec if usec > 0 else None
