"""The bridge: the daemon's alert socket to MQTT, and its metrics file over HTTP.

The detector's unit allows no internet socket (``RestrictAddressFamilies=AF_CAN AF_UNIX``,
``IPAddressDeny=any``): whatever reaches the network runs in this second process, under a unit
of its own (``systemd/canspoofd-bridge.service``), as another user in the group that may read
the socket. A flaw in the MQTT or TLS stack then lands in a process that can read events and
nothing else: not the bus, not the GPS port, not the detector's state.

It is a client of the alert socket like any other (``sinks/alert_socket.py``): it receives the
running daemon's ``started`` line, then every event as one JSON line, and hands each line, as it
is, to the MQTT publisher (``sinks/mqtt.py``: QoS 1, a bounded queue, the latest ``state``
retained). The connection is the inputs' ``Supervisor``: served until it fails (the daemon
stopped or restarted), re-opened with the inputs' ``Backoff``, counted (``daemon_failures``,
``daemon_reconnects``). The same daemon's ``started`` line, met again on a reconnect, is not
published twice. Events the daemon wrote while no bridge was connected are not on the socket and
are not recovered: the daemon's events file has them.

The bridge cannot slow the daemon: the daemon queues at most 256 lines per client
(``alert_socket.DEFAULT_QUEUE_SIZE``) and drops, for that client alone, what a full queue
cannot take (``alert_events_dropped`` in the daemon's summary and metrics). The bridge only
reads; the MQTT queue is its own.

``--metrics-port`` serves the daemon's ``--metrics-file`` as it stands at each request, so
the daemon needs no HTTP port either.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from canspoofd.log import get_logger, worth_logging
from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff
from canspoofd.model.events import IntegrityState, Started
from canspoofd.sinks.metrics import DEFAULT_HOST, MetricsServer
from canspoofd.sinks.mqtt import DEFAULT_FLUSH_TIMEOUT_S, MqttConfig, MqttPublisher
from canspoofd.sources.supervisor import SourceState, Supervisor

# The daemon's longest line is a summary or an alarm of a few kB; a line past this is not its.
LINE_LIMIT_BYTES = 1 << 20
CONNECT_TIMEOUT_S = 1.0
STATUS_PERIOD_S = 5.0


@dataclass(frozen=True, slots=True)
class BridgeConfig:
    mqtt: MqttConfig
    alert_socket: Path
    backoff: Backoff = DEFAULT_BACKOFF
    flush_timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S  # at stop, for what is still queued
    metrics_file: Path | None = None
    metrics_port: int | None = None  # 0: any free port (tests)
    metrics_host: str = DEFAULT_HOST


def event_kind(payload: bytes) -> str | None:
    """The ``event`` key of a JSON-object line, or None if the line is not one."""
    try:
        record = json.loads(payload)
    except ValueError:  # UnicodeDecodeError and JSONDecodeError both are
        return None
    kind = record.get("event") if isinstance(record, dict) else None
    return kind if isinstance(kind, str) else None


class AlertSocketLink:
    """The alert socket as a supervised link: each line, newline and all, to ``on_line``."""

    def __init__(self, path: Path, on_line: Callable[[bytes], None]) -> None:
        self.path = path
        self._on_line = on_line
        self._sock: socket.socket | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._error: BaseException = ConnectionError(f"not connected to {path} yet")

    def reopen(self) -> Mapping[str, object]:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(CONNECT_TIMEOUT_S)  # a local connect waits only on a full backlog
            sock.connect(str(self.path))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        return {"socket": str(self.path)}

    def open_failed(self, exc: OSError) -> None:
        """The first connection failed: serving starts with that failure."""
        self._error = exc

    async def serve(self) -> BaseException:
        if self._sock is None:
            return self._error
        try:
            reader, self._writer = await asyncio.open_unix_connection(
                sock=self._sock, limit=LINE_LIMIT_BYTES
            )
            while True:
                self._on_line(await reader.readuntil(b"\n"))
        except asyncio.IncompleteReadError:
            return ConnectionResetError(f"the daemon closed {self.path}")
        except (OSError, asyncio.LimitOverrunError) as exc:
            return exc

    async def drop(self) -> None:
        writer, sock = self._writer, self._sock
        self._writer = self._sock = None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
        elif sock is not None:
            sock.close()


class Bridge:
    """The alert socket's lines to the MQTT publisher; ``serve`` runs it until a stop."""

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.log = get_logger("bridge", socket=str(config.alert_socket))
        self.publisher = MqttPublisher(config.mqtt)
        self.link = AlertSocketLink(config.alert_socket, self.on_line)
        self.supervisor = Supervisor(
            "daemon", self.link, self.log, retry_on=(OSError,), backoff=config.backoff
        )
        self.metrics_server: MetricsServer | None = None
        self._started: bytes | None = None
        self.received = 0
        self.published = 0
        self.bad_lines = 0  # not a JSON object with an "event" key: not published
        self.started_repeated = 0  # the same daemon's started line again, after a reconnect
        self.metrics_read_failed = 0
        self.failed = False  # a task ended by a bug (logged): the process exits non-zero

    def on_line(self, line: bytes) -> None:
        self.supervisor.progressed()
        self.received += 1
        payload = line.removesuffix(b"\n")
        kind = event_kind(payload)
        if kind is None:
            self.bad_lines += 1
            if worth_logging(self.bad_lines):
                self.log.warning(
                    "bridge_bad_line",
                    count=self.bad_lines,
                    head=payload[:80].decode("utf-8", "replace"),
                )
            return
        if kind == Started.kind:
            if payload == self._started:
                self.started_repeated += 1
                return
            self._started = payload
        self.publisher.publish_line(payload, state=kind == IntegrityState.kind)
        self.published += 1

    def counts(self) -> dict[str, int]:
        counts = {
            "lines_received": self.received,
            "lines_published": self.published,
            "bad_lines": self.bad_lines,
            "started_repeated": self.started_repeated,
            "daemon_failures": self.supervisor.failures,
            "daemon_reconnects": self.supervisor.reconnects,
            **self.publisher.stats(),
        }
        if self.metrics_server is not None:
            counts.update(
                metrics_served=self.metrics_server.served,
                metrics_read_failed=self.metrics_read_failed,
            )
        return counts

    def status(self) -> str:
        daemon = "up" if self.supervisor.state is SourceState.UP else "down"
        mqtt = "up" if self.publisher.connected else "down"
        return (
            f"daemon {daemon}, mqtt {mqtt}, {self.published} published, "
            f"{self.publisher.queued} queued, {self.publisher.dropped} dropped"
        )

    def read_metrics(self) -> str:
        """The daemon's metrics file as it stands; a comment alone while it cannot be read."""
        path = self.config.metrics_file
        assert path is not None
        try:
            return path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            self.metrics_read_failed += 1
            reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8"
            if worth_logging(self.metrics_read_failed):
                self.log.warning(
                    "bridge_metrics_unreadable",
                    path=str(path),
                    error=reason,
                    count=self.metrics_read_failed,
                )
            return f"# canspoofd bridge: cannot read {path}: {reason}\n"

    def first_connect(self) -> None:
        try:
            fields = self.link.reopen()
        except OSError as exc:
            self.link.open_failed(exc)
            self.log.warning("daemon_not_up", error=exc.strerror or str(exc))
        else:
            self.supervisor.state = SourceState.UP
            self.log.info("daemon_up", **fields)

    async def serve(
        self,
        stop: asyncio.Event,
        *,
        handle_signals: bool = False,
        on_ready: Callable[[str], object] = lambda status: None,
        on_status: Callable[[str], object] = lambda status: None,
    ) -> dict[str, int]:
        """Bridge until ``stop`` is set (or SIGTERM/SIGINT); flush MQTT; the counts."""
        loop = asyncio.get_running_loop()
        if handle_signals:
            for signum in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(signum, stop.set)
        cfg = self.config
        if cfg.metrics_file is not None and cfg.metrics_port is not None:
            self.metrics_server = MetricsServer(
                self.read_metrics, cfg.metrics_port, cfg.metrics_host
            )
            await self.metrics_server.start()
        self.first_connect()
        tasks = [
            asyncio.create_task(self.publisher.run(), name="mqtt"),
            asyncio.create_task(self.supervisor.run(), name="alert socket"),
        ]
        self.log.info(
            "bridge_started", topic=self.publisher.events_topic, metrics_port=self._metrics_port()
        )
        on_ready(self.status())
        stopper = asyncio.create_task(stop.wait())
        failed = False
        try:
            while not failed:
                done, _ = await asyncio.wait(
                    {stopper, *tasks}, timeout=STATUS_PERIOD_S, return_when=asyncio.FIRST_COMPLETED
                )
                if stopper in done:
                    break
                for task in done:  # neither ends but by a bug: say so, and stop (systemd restarts)
                    error = repr(task.exception())
                    self.log.error("bridge_task_failed", task=task.get_name(), error=error)
                    failed = True
                on_status(self.status())
        finally:
            tasks[1].cancel()  # nothing more comes in; what came goes out first
            flushed = await self.publisher.flush(cfg.flush_timeout_s)
            stopper.cancel()
            tasks[0].cancel()
            await asyncio.gather(stopper, *tasks, return_exceptions=True)
            await self.link.drop()
            if self.metrics_server is not None:
                await self.metrics_server.close()
            if handle_signals:
                for signum in (signal.SIGTERM, signal.SIGINT):
                    loop.remove_signal_handler(signum)
        self.failed = failed
        counts = self.counts()
        self.log.info("bridge_stopped", unsent=0 if flushed else self.publisher.queued, **counts)
        return counts

    def _metrics_port(self) -> int | None:
        return None if self.metrics_server is None else self.metrics_server.port
