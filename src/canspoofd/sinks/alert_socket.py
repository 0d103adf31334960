"""The alert socket: a Unix stream socket that fans the JSON-lines event stream out to local clients.

Any number of clients may connect (`socat - UNIX-CONNECT:/run/canspoofd/alerts.sock`)
and each receives the running daemon's ``started`` event first (so it knows
what it is listening to, whenever it joined), then every event published
after it connected. Detection never
waits for a client: ``publish`` only puts the line on each client's bounded
queue, and a per-client task writes it out. When a client's queue is full (it
stopped reading) the line is dropped for that client alone, counted and
logged. A client that hangs up or errors is disconnected and forgotten.
"""

from __future__ import annotations

import asyncio
import errno
import os
import socket
import stat
from pathlib import Path

from canspoofd.errors import SourceError
from canspoofd.events import Event, Started
from canspoofd.log import get_logger, worth_logging

DEFAULT_QUEUE_SIZE = 256
# Owner and group may connect; GPS positions are personal data, so not everyone.
SOCKET_MODE = 0o660
CLOSE_TIMEOUT_S = 1.0


class _Client:
    def __init__(self, server: "AlertSocketServer", number: int, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, queue_size: int) -> None:
        self.server = server
        self.number = number
        self.reader = reader
        self.writer = writer
        self.queue: asyncio.Queue[bytes] = asyncio.Queue(maxsize=queue_size)
        self.sent = 0
        self.dropped = 0

    def offer(self, line: bytes) -> None:
        try:
            self.queue.put_nowait(line)
        except asyncio.QueueFull:
            self.dropped += 1
            self.server.dropped += 1
            if worth_logging(self.dropped):
                self.server.log.warning("alert_client_slow", client=self.number, dropped=self.dropped,
                                        queue=self.queue.maxsize)

    async def pump(self) -> None:
        while True:
            line = await self.queue.get()
            self.writer.write(line)
            await self.writer.drain()
            self.sent += 1

    async def watch_hangup(self) -> None:
        # Clients only listen; reading tells us when they hang up (EOF). Anything they send is ignored.
        while await self.reader.read(4096):
            pass


class AlertSocketServer:
    def __init__(self, path: Path, *, queue_size: int = DEFAULT_QUEUE_SIZE) -> None:
        self.path = path
        self.queue_size = queue_size
        self.log = get_logger("alerts").bind(logger="alerts", socket=str(path))
        self._server: asyncio.AbstractServer | None = None
        self._clients: dict[int, _Client] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        self._inode: int | None = None
        self._started: bytes | None = None
        self.connected_total = 0
        self.dropped = 0

    @property
    def clients(self) -> int:
        return len(self._clients)

    async def start(self) -> None:
        self._prepare_path()
        try:
            self._server = await asyncio.start_unix_server(self._on_connect, path=str(self.path))
        except OSError as exc:
            raise SourceError(f"cannot listen on alert socket {self.path}: {exc.strerror or exc}: pass "
                              "--alert-socket PATH (a writable directory, path under 108 bytes)") from None
        os.chmod(self.path, SOCKET_MODE)
        self._inode = os.stat(self.path).st_ino
        self.log.info("alert_socket_listening")

    def _prepare_path(self) -> None:
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SourceError(f"cannot create {parent} for the alert socket: {exc.strerror}: pass "
                              "--alert-socket PATH in a writable directory (systemd: RuntimeDirectory=canspoofd)") from None
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SourceError(f"{self.path} exists and is not a socket: remove it or pass --alert-socket PATH")
        if _someone_listening(self.path):
            raise SourceError(f"alert socket {self.path} is in use by another canspoofd: stop it "
                              "or pass --alert-socket PATH")
        self.path.unlink()  # stale: left by a daemon that did not shut down cleanly
        self.log.info("alert_socket_stale_removed")

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connected_total += 1
        client = _Client(self, self.connected_total, reader, writer, self.queue_size)
        self._clients[client.number] = client
        if self._started is not None:
            client.offer(self._started)
        self.log.info("alert_client_connected", client=client.number, clients=len(self._clients))
        handler = asyncio.current_task()
        if handler is not None:
            self._handlers.add(handler)
        pump = asyncio.create_task(client.pump())
        hangup = asyncio.create_task(client.watch_hangup())
        self._tasks.update((pump, hangup))
        reason = "closed"
        try:
            done, _ = await asyncio.wait({pump, hangup}, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if not task.cancelled() and task.exception() is not None:
                    reason = f"error: {task.exception()}"
        finally:
            for task in (pump, hangup):
                task.cancel()
            await asyncio.gather(pump, hangup, return_exceptions=True)
            self._tasks.difference_update((pump, hangup))
            self._clients.pop(client.number, None)
            writer.close()
            try:
                # A client that stopped reading never lets the close complete: cut it off.
                await asyncio.wait_for(writer.wait_closed(), CLOSE_TIMEOUT_S)
            except (OSError, asyncio.TimeoutError):
                writer.transport.abort()
            if handler is not None:
                self._handlers.discard(handler)
            self.log.info("alert_client_disconnected", client=client.number, reason=reason,
                          sent=client.sent, dropped=client.dropped, clients=len(self._clients))

    def publish(self, event: Event) -> None:
        line = (event.to_json() + "\n").encode()
        if event.kind == Started.kind:
            self._started = line
        for client in list(self._clients.values()):
            client.offer(line)

    async def flush(self, timeout_s: float = 1.0) -> None:
        """Give clients a moment to receive what is queued (the summary at shutdown)."""
        async def drained() -> None:
            while any(not c.queue.empty() for c in self._clients.values()):
                await asyncio.sleep(0.01)
        try:
            await asyncio.wait_for(drained(), timeout_s)
        except asyncio.TimeoutError:
            pass

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        # Let each connection handler finish its own clean-up (close, log) before the loop
        # ends; a handler left running would be cancelled by asyncio.run mid-close.
        if self._handlers:
            await asyncio.wait(set(self._handlers), timeout=2 * CLOSE_TIMEOUT_S)
        for client in list(self._clients.values()):
            client.writer.transport.abort()
        self._clients.clear()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        try:
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                self.path.unlink()  # only our own socket: a successor may already have bound the path
        except FileNotFoundError:
            pass


def _someone_listening(path: Path) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
    except OSError as exc:
        if exc.errno in (errno.ECONNREFUSED, errno.ENOENT):
            return False
        return True  # e.g. EAGAIN: a listener with a full backlog is still a listener
    else:
        return True
    finally:
        probe.close()
