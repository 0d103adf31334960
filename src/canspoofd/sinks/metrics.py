"""Metrics in the Prometheus text format: a node_exporter textfile, and HTTP when asked.

Every count of the summary is a counter, ``canspoofd_<count>_total`` (``frames``,
``fixes``, ``alerts``, each rejection's own counter, the daemon's ``can_reconnects``,
``mqtt_dropped``, ...); the current state is gauges: ``canspoofd_gps_trusted``,
``canspoofd_alarm_latched``, ``canspoofd_gps_outage`` (1 while no fix), and
``canspoofd_integrity_state{state="..."}``, 1 for the latest ``state`` event's state and 0 for
the others (UNKNOWN until one passes), the format's way of showing an enum.

``--metrics-file PATH`` writes them for node_exporter's textfile collector (which reads only
``*.prom``), every ``--metrics-period`` seconds, through a temporary file renamed over PATH, so
the collector never reads half a file. ``--metrics-port PORT`` serves ``GET /metrics`` on
127.0.0.1 (``--metrics-host`` to change it) with asyncio's streams; nothing else is served.

The format (text exposition 0.0.4: ``# HELP``, ``# TYPE``, then ``name{label="value"} number``
per line) is written here rather than with prometheus-client: it is a few dozen lines for the
handful of families we have, exact to the format's escaping rules, and the in-car daemon carries
no dependency for it. Nothing here reads the engine: the shell hands a ``Reading``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import get_args

from canspoofd.errors import SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.events import Event, IntegrityState, IntegrityStateName

PREFIX = "canspoofd"
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PERIOD_S = 15.0  # Prometheus's default scrape interval
INTEGRITY_STATES: tuple[IntegrityStateName, ...] = get_args(IntegrityStateName)
# node_exporter runs as its own user; the counters carry no position, only the vehicle's id.
FILE_MODE = 0o644
# A scraper sends one short request line and a few headers; anything slower or longer is cut off.
REQUEST_TIMEOUT_S = 5.0
MAX_REQUEST_BYTES = 8192
MAX_CLIENTS = 8

_INVALID = re.compile(r"[^a-zA-Z0-9_]")


@dataclass(frozen=True, slots=True)
class Gauge:
    value: float
    help: str


@dataclass(frozen=True, slots=True)
class Reading:
    """What the metrics say at one moment: counts, current-state gauges, the integrity state,
    and ``info`` labels (vehicle, method, detector, ...) on ``canspoofd_info 1``."""

    counters: Mapping[str, int]
    gauges: Mapping[str, Gauge] = field(default_factory=dict)
    state: IntegrityStateName = "UNKNOWN"
    info: Mapping[str, str] = field(default_factory=dict)


def metric_name(name: str) -> str:
    """``canspoofd_`` and the name with every character outside [a-zA-Z0-9_] as ``_``."""
    return f"{PREFIX}_{_INVALID.sub('_', name)}"


def _escape_label(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _escape_help(text: str) -> str:
    return text.replace("\\", "\\\\").replace("\n", "\\n")


def _number(value: float) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int):
        return str(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value))


def _family(name: str, kind: str, help_text: str, samples: list[str]) -> list[str]:
    return [f"# HELP {name} {_escape_help(help_text)}", f"# TYPE {name} {kind}", *samples]


def render(reading: Reading) -> str:
    """The text format: one family per counter and gauge, each with its HELP and TYPE."""
    lines: list[str] = []
    if reading.info:
        labels = ",".join(f'{key}="{_escape_label(v)}"' for key, v in sorted(reading.info.items()))
        lines += _family(
            metric_name("info"), "gauge", "what runs: always 1", [f"{PREFIX}_info{{{labels}}} 1"]
        )
    for key, gauge in sorted(reading.gauges.items()):
        name = metric_name(key)
        lines += _family(name, "gauge", gauge.help, [f"{name} {_number(gauge.value)}"])
    state_name = metric_name("integrity_state")
    lines += _family(
        state_name,
        "gauge",
        "the integrity state of the latest state event: 1 for it, 0 for the others",
        [f'{state_name}{{state="{s}"}} {int(s == reading.state)}' for s in INTEGRITY_STATES],
    )
    for key, value in sorted(reading.counters.items()):
        name = metric_name(key.removesuffix("_total")) + "_total"
        lines += _family(
            name,
            "counter",
            f"the summary's {key} count (docs/design.md: hostile input and its counters)",
            [f"{name} {int(value)}"],
        )
    return "\n".join(lines) + "\n"


class StateTracker:
    """A sink that remembers the latest ``state`` event's integrity state."""

    def __init__(self) -> None:
        self.state: IntegrityStateName = "UNKNOWN"

    def publish(self, event: Event) -> None:
        if isinstance(event, IntegrityState):
            self.state = event.state

    def close(self) -> None:
        pass


class MetricsTextfile:
    """The node_exporter textfile: written whole to a temporary file, renamed over the path."""

    def __init__(self, path: Path) -> None:
        if path.suffix != ".prom":
            raise SourceError(
                f"--metrics-file {path}: node_exporter's textfile collector reads only *.prom "
                "files: name it e.g. canspoofd.prom in its --collector.textfile.directory"
            )
        self.path = path
        self.log = get_logger("metrics", path=str(path))
        # A dot-name without .prom: the collector skips it while it is being written.
        self._tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        self.written = 0
        self.write_failed = 0
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SourceError(
                f"cannot create {path.parent} for --metrics-file: {exc.strerror}: pass a "
                "writable directory (node_exporter's textfile directory)"
            ) from None

    def write(self, text: str) -> bool:
        """Replace the file with ``text``; a failure (full disk) is counted, logged, not raised."""
        try:
            fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, FILE_MODE)
            try:
                os.fchmod(fd, FILE_MODE)  # whatever the umask (the unit's is 0077)
                data = text.encode()
                written = 0
                while written < len(data):
                    written += os.write(fd, data[written:])
            finally:
                os.close(fd)
            os.replace(self._tmp, self.path)
        except OSError as exc:
            self.write_failed += 1
            with contextlib.suppress(OSError):
                self._tmp.unlink()
            if worth_logging(self.write_failed):
                self.log.error(
                    "metrics_write_failed", error=exc.strerror or str(exc), count=self.write_failed
                )
            return False
        self.written += 1
        return True


class MetricsServer:
    """``GET /metrics`` over HTTP/1.0-style one-shot connections, bound to ``host:port``."""

    def __init__(self, render_now: Callable[[], str], port: int, host: str = DEFAULT_HOST) -> None:
        self.render_now = render_now
        self.host = host
        self.requested_port = port
        self.port: int | None = None  # the bound port (port 0 picks a free one)
        self.log = get_logger("metrics_http")
        self._server: asyncio.Server | None = None
        self._clients = 0
        self.served = 0
        self.refused = 0
        self.bad_requests = 0

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(
                self._handle, self.host, self.requested_port, limit=MAX_REQUEST_BYTES
            )
        except OSError as exc:
            raise SourceError(
                f"cannot serve metrics on {self.host}:{self.requested_port}: "
                f"{exc.strerror or exc}: pass another --metrics-port (under systemd, serve them "
                "from canspoofd-bridge.service: the detector's unit has no AF_INET)"
            ) from None
        self.port = self._server.sockets[0].getsockname()[1]
        self.log.info("metrics_listening", host=self.host, port=self.port)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients += 1
        try:
            if self._clients > MAX_CLIENTS:
                self.refused += 1
                await self._reply(writer, 503, "Service Unavailable", "too many clients\n")
                return
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
            except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
                self.bad_requests += 1
                await self._reply(writer, 400, "Bad Request", "bad request\n")
                return
            request = head.split(b"\r\n", 1)[0].decode("latin-1").split()
            if len(request) != 3 or not request[2].startswith("HTTP/"):
                self.bad_requests += 1
                await self._reply(writer, 400, "Bad Request", "bad request\n")
            elif request[0] not in ("GET", "HEAD"):
                await self._reply(
                    writer, 405, "Method Not Allowed", "GET only\n", extra="Allow: GET, HEAD\r\n"
                )
            elif request[1].split("?", 1)[0] != "/metrics":
                await self._reply(writer, 404, "Not Found", "only /metrics is served\n")
            else:
                self.served += 1
                await self._reply(
                    writer,
                    200,
                    "OK",
                    self.render_now(),
                    content_type=CONTENT_TYPE,
                    body=request[0] == "GET",
                )
        except (ConnectionError, TimeoutError):
            pass
        finally:
            self._clients -= 1
            writer.close()
            with contextlib.suppress(OSError, TimeoutError):
                await asyncio.wait_for(writer.wait_closed(), REQUEST_TIMEOUT_S)

    @staticmethod
    async def _reply(
        writer: asyncio.StreamWriter,
        status: int,
        reason: str,
        text: str,
        *,
        content_type: str = "text/plain; charset=utf-8",
        extra: str = "",
        body: bool = True,
    ) -> None:
        data = text.encode()
        head = (
            f"HTTP/1.1 {status} {reason}\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {len(data)}\r\nConnection: close\r\n{extra}\r\n"
        ).encode()
        writer.write(head + data if body else head)
        await asyncio.wait_for(writer.drain(), REQUEST_TIMEOUT_S)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), REQUEST_TIMEOUT_S)
            self._server = None
