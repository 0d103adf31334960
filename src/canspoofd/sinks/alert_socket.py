"""The alert socket: a Unix stream socket that fans the JSON-lines events out to local clients.

Up to ``max_clients`` clients may connect (`socat - UNIX-CONNECT:/run/canspoofd/alerts.sock`)
and each receives the running daemon's ``started`` event first (so it knows
what it is listening to, whenever it joined), then every event published
after it connected. Detection never
waits for a client: ``publish`` only puts the line on each client's bounded
queue, and a per-client task writes it out. When a client's queue is full (it
stopped reading) the line is dropped for that client alone, counted and
logged. A client that hangs up or errors is disconnected and forgotten.

Connections are accepted one at a time by our own loop over ``sock_accept``
rather than asyncio's server. Each client holds a descriptor, and the daemon
needs descriptors of its own (the bus, the GPS port, the events file, the state
file); asyncio's server accepts whatever is queued, and when descriptors run
out it logs ``socket.accept() out of system resource`` up to a hundred times
per loop turn, on stderr. Here a client over the cap is accepted and closed
at once (``refused``), an accept that fails (for want of descriptors or memory)
is counted (``accept_failed``) and retried after ``ACCEPT_RETRY_S``, and both
are logged as JSON at a rate ``worth_logging`` keeps readable.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import resource
import socket
import stat
from dataclasses import dataclass
from pathlib import Path

from canspoofd.errors import SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.events import Event, Started

DEFAULT_QUEUE_SIZE = 256
# Enough for every local consumer (a logger, a UI, gpsd's helpers); each one costs a descriptor.
DEFAULT_MAX_CLIENTS = 64
# Owner and group may connect; GPS positions are personal data, so not everyone.
SOCKET_MODE = 0o660
PARENT_MODE = 0o750
CLOSE_TIMEOUT_S = 1.0
BACKLOG = 16
# As asyncio's own server waits after EMFILE (asyncio.constants.ACCEPT_RETRY_DELAY).
ACCEPT_RETRY_S = 1.0


@dataclass(frozen=True, slots=True)
class DescriptorBudget:
    """What RLIMIT_NOFILE leaves for clients: ``room = soft limit - open now - reserve``."""

    nofile_soft: int | None  # None: unlimited
    open_now: int
    reserve: int

    @property
    def room(self) -> int | None:
        return (
            None
            if self.nofile_soft is None
            else max(0, self.nofile_soft - self.open_now - self.reserve)
        )


def descriptor_budget(reserve: int) -> DescriptorBudget:
    """The process's descriptor limit and use now (from /proc/self/fd; 0 where there is none)."""
    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        open_now = len(os.listdir("/proc/self/fd")) - 1  # less the one listdir itself held
    except OSError:
        open_now = 0
    return DescriptorBudget(None if soft == resource.RLIM_INFINITY else soft, open_now, reserve)


class _Client:
    def __init__(
        self,
        server: AlertSocketServer,
        number: int,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        queue_size: int,
    ) -> None:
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
                self.server.log.warning(
                    "alert_client_slow",
                    client=self.number,
                    dropped=self.dropped,
                    queue=self.queue.maxsize,
                )

    async def pump(self) -> None:
        while True:
            line = await self.queue.get()
            self.writer.write(line)
            await self.writer.drain()
            self.sent += 1

    async def watch_hangup(self) -> None:
        # Clients only listen; reading tells us when they hang up (EOF). What they send is ignored.
        while await self.reader.read(4096):
            pass


class AlertSocketServer:
    def __init__(
        self,
        path: Path,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        max_clients: int = DEFAULT_MAX_CLIENTS,
    ) -> None:
        self.path = path
        self.queue_size = queue_size
        self.max_clients = max_clients
        self.log = get_logger("alerts", socket=str(path))
        self._listener: socket.socket | None = None
        self._acceptor: asyncio.Task[None] | None = None
        self._clients: dict[int, _Client] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self._handlers: set[asyncio.Task[None]] = set()
        self._inode: int | None = None
        self._started: bytes | None = None
        self.connected_total = 0
        self.dropped = 0
        self.refused = 0  # over max_clients: closed at once
        self.accept_failed = (
            0  # accept() errors: out of descriptors (EMFILE, ENFILE) or memory, mostly
        )

    @property
    def clients(self) -> int:
        return len(self._clients)

    async def start(self) -> None:
        self._prepare_path()
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(self.path))
            listener.listen(BACKLOG)
            listener.setblocking(False)
            os.chmod(self.path, SOCKET_MODE)
            self._inode = os.stat(self.path).st_ino
        except OSError as exc:
            listener.close()
            raise SourceError(
                f"cannot listen on alert socket {self.path}: {exc.strerror or exc}: pass "
                "--alert-socket PATH (a writable directory, path under 108 bytes)"
            ) from None
        self._listener = listener
        self._acceptor = asyncio.create_task(
            self._accept_loop(listener), name="alert socket accept"
        )
        self._acceptor.add_done_callback(self._acceptor_done)
        self.log.info("alert_socket_listening", max_clients=self.max_clients)

    def _acceptor_done(self, task: asyncio.Task[None]) -> None:
        # Nobody awaits the accept loop until close(): an end other than cancellation must be seen.
        if not task.cancelled() and task.exception() is not None:
            self.log.error("alert_socket_accept_stopped", error=repr(task.exception()))

    async def _accept_loop(self, listener: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, _ = await loop.sock_accept(listener)
            except OSError as exc:  # EMFILE and the like; whatever it is, the listener must live on
                self.accept_failed += 1
                if worth_logging(self.accept_failed):
                    self.log.error(
                        "alert_accept_failed",
                        error=exc.strerror or str(exc),
                        count=self.accept_failed,
                        retry_s=ACCEPT_RETRY_S,
                        clients=len(self._handlers),
                    )
                await asyncio.sleep(ACCEPT_RETRY_S)
                continue
            if len(self._handlers) >= self.max_clients:
                conn.close()  # before anything else: this descriptor is what the cap protects
                self.refused += 1
                if worth_logging(self.refused):
                    self.log.warning(
                        "alert_client_refused", refused=self.refused, max_clients=self.max_clients
                    )
                continue
            handler = asyncio.create_task(self._serve(conn), name="alert client")
            self._handlers.add(handler)
            handler.add_done_callback(self._handlers.discard)

    async def _serve(self, conn: socket.socket) -> None:
        try:
            reader, writer = await asyncio.open_unix_connection(sock=conn)
        except OSError:
            conn.close()
            return
        await self._on_connect(reader, writer)

    def _prepare_path(self) -> None:
        parent = self.path.parent
        try:
            # Created by us, only owner and group may look inside (systemd: RuntimeDirectoryMode=).
            parent.mkdir(mode=PARENT_MODE, parents=True, exist_ok=True)
        except OSError as exc:
            raise SourceError(
                f"cannot create {parent} for the alert socket: {exc.strerror}: pass "
                "--alert-socket PATH in a writable directory (systemd: RuntimeDirectory=canspoofd)"
            ) from None
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise SourceError(
                f"{self.path} exists and is not a socket: remove it or pass --alert-socket PATH"
            )
        if _someone_listening(self.path):
            raise SourceError(
                f"alert socket {self.path} is in use by another canspoofd: stop it "
                "or pass --alert-socket PATH"
            )
        self.path.unlink()  # stale: left by a daemon that did not shut down cleanly
        self.log.info("alert_socket_stale_removed")

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connected_total += 1
        client = _Client(self, self.connected_total, reader, writer, self.queue_size)
        self._clients[client.number] = client
        if self._started is not None:
            client.offer(self._started)
        self.log.info("alert_client_connected", client=client.number, clients=len(self._clients))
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
            except (TimeoutError, OSError):
                writer.transport.abort()
            self.log.info(
                "alert_client_disconnected",
                client=client.number,
                reason=reason,
                sent=client.sent,
                dropped=client.dropped,
                clients=len(self._clients),
            )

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

        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(drained(), timeout_s)

    async def close(self) -> None:
        if self._acceptor is not None:
            self._acceptor.cancel()
            await asyncio.gather(self._acceptor, return_exceptions=True)
            self._acceptor = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for task in list(self._tasks):
            task.cancel()
        # Let each connection handler finish its own clean-up (close, log) before the loop
        # ends; a handler left running would be cancelled by asyncio.run mid-close.
        if self._handlers:
            await asyncio.wait(set(self._handlers), timeout=2 * CLOSE_TIMEOUT_S)
        for client in list(self._clients.values()):
            client.writer.transport.abort()
        self._clients.clear()
        try:
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                # Only our own socket: a successor may already have bound the path.
                self.path.unlink()
        except FileNotFoundError:
            pass


def _someone_listening(path: Path) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
    except OSError as exc:
        # Refused or absent: nobody. Anything else (EAGAIN: a listener with a full backlog)
        # is still a listener.
        return exc.errno not in (errno.ECONNREFUSED, errno.ENOENT)
    else:
        return True
    finally:
        probe.close()
