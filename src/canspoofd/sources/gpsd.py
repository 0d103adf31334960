"""Live GPS input from gpsd: ``--gps gpsd://[HOST[:PORT]][/DEVICE][?watch=tpv]`` (default
localhost:2947).

We connect to gpsd's TCP port and send ``?WATCH={"enable":true,"nmea":true}``
(with ``"device"`` when the URL names one), so gpsd hands over its NMEA: a
NMEA receiver's own sentences unchanged, a binary one's (UBX, SiRF) as
gpsd's pseudo-NMEA. We ask for NMEA rather than JSON TPV so that every fix
goes through the one strict parser (core/nmea.py: the same range checks and
the same counted rejections as a serial port), the receiver's sentences can
be forwarded unchanged by ``--nmea-out`` while trusted, and the repeat
detection sees the receiver's own text. gpsd's JSON replies (VERSION,
DEVICES, WATCH, ERROR) are gpsd's, not the receiver's: they are counted in
``gpsd_messages`` and an ERROR is logged, never fed to the engine.

``?watch=tpv`` watches gpsd's JSON TPV reports instead
(``?WATCH={"enable":true,"json":true}``): each is made a fix by ``core/tpv.py``, held to the
NMEA parser's ranges, and handed on as a fix (``on_fix``); there is then no receiver text to
forward, so ``--nmea-out`` writes the fixes as NMEA of its own.

Each line is stamped with its receive time, as the serial source does
(nmea_source.py). A closed connection (gpsd restarted) or a socket error is
a failure the reconnect supervisor (supervisor.py) handles with the same
backoff as the serial port. The connect is blocking with a short timeout
(CONNECT_TIMEOUT_S): gpsd is local, where a refused connect returns at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, NoReturn
from urllib.parse import parse_qs, urlsplit

from canspoofd.errors import SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff
from canspoofd.sources.nmea_source import READ_CHUNK, LineHandler, LineStream, Stamp
from canspoofd.sources.supervisor import Sleep, SourceState, Supervisor

Watch = Literal["nmea", "tpv"]
ReportHandler = Callable[[dict[str, Any], float], None]  # (a TPV report, receive time)

SCHEME = "gpsd://"
DEFAULT_HOST = "localhost"
DEFAULT_PORT = 2947  # gpsd's IANA-assigned port
CONNECT_TIMEOUT_S = 1.0
# gpsd's longest reply is a DEVICES or SKY object of a few kB; this much without a newline is
# not gpsd talking, and is dropped as noise.
MAX_JSON_BYTES = 65536


@dataclass(frozen=True, slots=True)
class GpsdUrl:
    host: str
    port: int
    device: str | None = None
    watch: Watch = "nmea"

    def __str__(self) -> str:
        query = "?watch=tpv" if self.watch == "tpv" else ""
        return f"{SCHEME}{self.host}:{self.port}{self.device or ''}{query}"


def is_gpsd_url(text: str) -> bool:
    return text.startswith(SCHEME)


def parse_gpsd_url(text: str) -> GpsdUrl:
    """``gpsd://`` is localhost:2947; ``gpsd://HOST:PORT/dev/ttyACM0`` watches that device only."""
    if not is_gpsd_url(text):
        raise SourceError(f"{text!r} is not a gpsd URL: write gpsd://HOST:PORT (or gpsd://)")
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise SourceError(
            f"--gps {text}: {exc}: write gpsd://HOST:PORT, e.g. gpsd://127.0.0.1:2947"
        ) from None
    query = parse_qs(parts.query, keep_blank_values=True)
    watch = query.pop("watch", ["nmea"])
    if parts.fragment or query or len(watch) != 1 or watch[0] not in ("nmea", "tpv"):
        raise SourceError(
            f"--gps {text}: a gpsd URL takes only ?watch=nmea (the default) or ?watch=tpv"
        )
    return GpsdUrl(
        host=parts.hostname or DEFAULT_HOST,
        port=DEFAULT_PORT if port is None else port,
        device=parts.path or None,
        watch="tpv" if watch[0] == "tpv" else "nmea",
    )


def watch_command(device: str | None, watch: Watch = "nmea") -> bytes:
    """The WATCH that makes gpsd stream NMEA, or its JSON reports (gpsd_json(5): ?WATCH)."""
    request: dict[str, object] = {"enable": True, "nmea" if watch == "nmea" else "json": True}
    if device is not None:
        request["device"] = device
    return b"?WATCH=" + json.dumps(request, separators=(",", ":")).encode() + b"\n"


class GpsdSource(LineStream):
    """A supervised gpsd connection: ``open()`` once (may raise), ``run()`` until cancelled."""

    def __init__(
        self,
        url: GpsdUrl,
        on_line: LineHandler,
        *,
        backoff: Backoff = DEFAULT_BACKOFF,
        sleep: Sleep = asyncio.sleep,
        stamp: Stamp | None = None,
        on_report: ReportHandler | None = None,
    ) -> None:
        super().__init__(on_line, stamp)
        self.url = url
        self._on_report = on_report
        self._log = get_logger("gps", gpsd=str(url))
        self.supervisor = Supervisor(
            "gps", self, self._log, retry_on=(OSError,), backoff=backoff, sleep=sleep
        )
        self._sock: socket.socket | None = None
        self._buffer = bytearray()
        self.gpsd_messages = 0
        self.gpsd_errors = 0
        self.tpv_reports = 0

    def counters(self) -> dict[str, int]:
        """This source's figures for the daemon's status, by name."""
        return {
            **self.line_counters(),
            "gpsd_messages": self.gpsd_messages,
            "gpsd_errors": self.gpsd_errors,
            "gpsd_tpv_reports": self.tpv_reports,
        }

    def open(self) -> None:
        """The first connect: a failure is a one-line SourceError and the daemon does not start."""
        try:
            self._connect()
        except OSError as exc:
            raise SourceError(
                f"cannot reach gpsd at {self.url.host}:{self.url.port} ({exc.strerror or exc}): "
                "start it (systemctl start gpsd, or gpsd -N DEVICE) or fix --gps gpsd://HOST:PORT"
            ) from None
        self._log.info("gps_open")

    def _connect(self) -> None:
        sock = socket.create_connection((self.url.host, self.url.port), CONNECT_TIMEOUT_S)
        try:
            sock.sendall(watch_command(self.url.device, self.url.watch))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._buffer.clear()
        self._splitter.reset()
        self.supervisor.state = SourceState.UP

    async def run(self) -> NoReturn:
        if self._sock is None:
            raise RuntimeError("GpsdSource.run() before open()")
        await self.supervisor.run()

    # -- the supervised link (supervisor.Link) --------------------------------------------

    async def serve(self) -> BaseException:
        sock = self._sock
        if sock is None:
            raise RuntimeError("GpsdSource.serve() without a connection")
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[BaseException] = loop.create_future()

        def fail(exc: BaseException) -> None:
            loop.remove_reader(sock.fileno())
            if not failed.done():
                failed.set_result(exc)

        loop.add_reader(sock.fileno(), self._on_readable, sock, fail)
        return await failed

    async def drop(self) -> None:
        self._close_socket()

    def reopen(self) -> Mapping[str, object]:
        self._connect()
        return {}

    # -- reading --------------------------------------------------------------------------

    def _on_readable(self, sock: socket.socket, fail: Callable[[BaseException], None]) -> None:
        try:
            data = sock.recv(READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            fail(exc)
            return
        if not data:
            fail(EOFError("gpsd closed the connection"))
            return
        received = self._read_stamp()
        self._buffer += data
        while (end := self._buffer.find(b"\n")) >= 0:
            raw = bytes(self._buffer[: end + 1])
            del self._buffer[: end + 1]
            if raw.lstrip().startswith(b"{"):
                if self._on_json(raw, received):  # a fix handed on: the next gets a later stamp
                    self._last_stamp = received
                    received += 1e-6
                continue
            for line in self._splitter.feed(raw):
                received = self._deliver(line, received)
        if len(self._buffer) > MAX_JSON_BYTES:
            self._splitter.feed(bytes(self._buffer))  # counted as noise, a sentence start kept
            self._buffer.clear()

    def _on_json(self, raw: bytes, received: float) -> bool:
        """gpsd's own reply: counted; an ERROR (a bad WATCH, an unknown device) is logged; a TPV,
        when watched, is the receiver's fix, handed on (True)."""
        self.gpsd_messages += 1
        try:
            reply = json.loads(raw)
        except (ValueError, UnicodeDecodeError, RecursionError):
            return False
        if (
            self.url.watch == "tpv"
            and isinstance(reply, dict)
            and reply.get("class") == "TPV"
            and self._on_report is not None
        ):
            self.tpv_reports += 1
            self._counted()
            try:
                self._on_report(reply, received)
            except Exception:
                self._log.exception("gps_report_handler_failed")
            return True
        if isinstance(reply, dict) and reply.get("class") == "ERROR":
            self.gpsd_errors += 1
            if worth_logging(self.gpsd_errors):
                self._log.error(
                    "gpsd_error",
                    message=str(reply.get("message", ""))[:200],
                    count=self.gpsd_errors,
                )
        return False

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    async def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(ValueError, OSError):
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
        self._close_socket()
        self.supervisor.state = SourceState.CLOSED


def open_gpsd_source(
    url: str,
    on_line: LineHandler,
    *,
    backoff: Backoff = DEFAULT_BACKOFF,
    stamp: Stamp | None = None,
    on_report: ReportHandler | None = None,
) -> GpsdSource:
    source = GpsdSource(
        parse_gpsd_url(url), on_line, backoff=backoff, stamp=stamp, on_report=on_report
    )
    source.open()
    return source
