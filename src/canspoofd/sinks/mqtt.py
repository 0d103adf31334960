"""Events to an MQTT broker (`--mqtt mqtt://HOST:PORT[/PREFIX]`, `mqtts://` for TLS).

Every event goes, as the same JSON line as the events file, to ``PREFIX/<vehicle id>/events``,
and the latest ``state`` event (the integrity state) also to ``PREFIX/<vehicle id>/state``,
retained, so that a dashboard that subscribes later still learns where the car stands. QoS 1:
the broker acknowledges each message (PUBACK).

Detection never waits on the network. ``publish`` puts the line on a bounded queue and returns;
when the queue is full (a broker unreachable for long) the oldest line is dropped and counted
(``dropped``): the newest events are the ones a fleet wants, and the car's memory stays bounded.
The latest state is kept apart from the queue and never dropped. A publisher task (``run``, on
the daemon's asyncio loop; in replay ``MqttThread``, a thread with a loop of its own) connects
with aiomqtt, hands the queue over in order with up to ``MAX_IN_FLIGHT`` lines awaiting their
PUBACK, and takes a line off only once the broker acknowledged it: what a lost connection left
unacknowledged goes again, in order, on the next one (QoS 1 is at least once).
Connections are retried with the inputs' ``Backoff``, which starts again from its short wait
only once a message went through on the new connection.

aiomqtt is the optional ``mqtt`` extra, imported only when MQTT is asked for.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import ssl
import stat
import threading
import time
import tomllib
from collections import deque
from collections.abc import Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, NoReturn
from urllib.parse import unquote, urlsplit

from canspoofd.errors import CanspoofdError, SourceError
from canspoofd.log import get_logger, worth_logging
from canspoofd.model.backoff import Backoff
from canspoofd.model.events import Event, IntegrityState

DEFAULT_PORT = 1883
DEFAULT_TLS_PORT = 8883  # IANA's secure-mqtt
DEFAULT_PREFIX = "canspoofd"
# An hour of events at the alarm rates seen on the real drives, with room for position events at
# a few hertz for minutes; each line is a few hundred bytes, so at most a few MB held.
DEFAULT_QUEUE_SIZE = 10_000
DEFAULT_FLUSH_TIMEOUT_S = 5.0
# The broker's silence after which the connection counts as lost: MQTT's keep-alive, in seconds.
KEEPALIVE_S = 30
# How long one message may wait for its PUBACK before the connection is given up as stuck.
PUBLISH_TIMEOUT_S = 10.0
# Lines awaiting their PUBACK at once: paho's own default window (max_inflight_messages).
MAX_IN_FLIGHT = 20
# A broker back from an outage gets the queue within 30 s; a dead one costs an attempt per 30 s.
MQTT_BACKOFF = Backoff(initial_s=1.0, max_s=30.0)
MACHINE_ID = Path("/etc/machine-id")
AUTH_KEYS = frozenset({"username", "password", "ca_file", "cert_file", "key_file"})


def require_aiomqtt() -> ModuleType:
    """aiomqtt, or an error that says how to get it."""
    try:
        import aiomqtt
    except ImportError:
        raise CanspoofdError(
            "--mqtt needs aiomqtt, the mqtt extra: pip install 'canspoofd[mqtt]'"
        ) from None
    return aiomqtt


@dataclass(frozen=True, slots=True)
class MqttTarget:
    """Where to publish: ``mqtt[s]://HOST[:PORT][/PREFIX]``."""

    host: str
    port: int
    prefix: str
    tls: bool

    def topic(self, vehicle_id: str, leaf: str) -> str:
        return f"{self.prefix}/{vehicle_id}/{leaf}"


def parse_mqtt_url(text: str) -> MqttTarget:
    """``mqtt://broker:1883/fleet/eu`` is broker, port 1883, topics under ``fleet/eu/``.

    The port defaults to 1883 (8883 for ``mqtts://``), the prefix to ``canspoofd``. Credentials
    do not go in the URL (it shows in ``ps`` and the journal): they go in ``--mqtt-auth FILE``.
    """
    parts = urlsplit(text.strip())
    if parts.scheme not in ("mqtt", "mqtts"):
        raise SourceError(
            f"--mqtt {text!r}: the URL must start with mqtt:// or mqtts:// (TLS), "
            "e.g. mqtt://broker.example:1883/fleet"
        )
    if parts.username is not None or parts.password is not None:
        raise SourceError(  # without the URL: this message must not repeat the password
            "--mqtt: no user or password in the URL (it shows in ps and the journal): "
            "put them in a file given with --mqtt-auth FILE"
        )
    try:
        port = parts.port
    except ValueError:
        port = -1
    if not parts.hostname or port == -1 or port == 0:
        raise SourceError(
            f"--mqtt {text!r}: give a host and, if not the default, a port from 1 to 65535 "
            "(mqtt://HOST:PORT[/PREFIX])"
        )
    prefix = unquote(parts.path).strip("/") or DEFAULT_PREFIX
    if any(c in prefix for c in "+\0") or "//" in prefix or any(c in text for c in "?#"):
        raise SourceError(
            f"--mqtt {text!r}: the topic prefix must be plain topic levels (no +, #, empty "
            "levels, ? or #fragment), e.g. mqtt://broker/fleet/eu"
        )
    tls = parts.scheme == "mqtts"
    return MqttTarget(
        host=parts.hostname,
        port=port or (DEFAULT_TLS_PORT if tls else DEFAULT_PORT),
        prefix=prefix,
        tls=tls,
    )


def check_vehicle_id(vehicle_id: str) -> str:
    """A vehicle id usable as one topic level: not empty, no ``/``, ``+``, ``#`` or NUL."""
    if not vehicle_id or any(c in vehicle_id for c in "/+#\0") or not vehicle_id.isprintable():
        raise SourceError(
            f"--vehicle-id {vehicle_id!r} must be one printable MQTT topic level "
            "(not empty, no / + # characters), e.g. car-42"
        )
    return vehicle_id


def default_vehicle_id() -> str:
    """The machine id (/etc/machine-id: systemd's, stable across reboots), else the hostname."""
    with contextlib.suppress(OSError, UnicodeDecodeError):
        machine_id = MACHINE_ID.read_text().strip()
        if machine_id:
            return machine_id
    return socket.gethostname()


@dataclass(frozen=True, slots=True)
class MqttAuth:
    """What ``--mqtt-auth FILE`` holds (TOML): the broker's user and password, the CA to check
    its certificate against, and a client certificate and key; each optional."""

    username: str | None = None
    password: str | None = field(default=None, repr=False)
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None


def load_mqtt_auth(path: Path) -> MqttAuth:
    """Read the auth file; relative paths in it are relative to it. Unknown keys are refused."""
    try:
        text = path.read_text()
        mode = path.stat().st_mode
    except OSError as exc:
        raise SourceError(
            f"cannot read --mqtt-auth {path}: {exc.strerror}: give a readable TOML file"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SourceError(f"--mqtt-auth {path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - AUTH_KEYS)
    if unknown:
        raise SourceError(
            f"--mqtt-auth {path}: unknown keys {', '.join(unknown)}; the keys are "
            f"{', '.join(sorted(AUTH_KEYS))}"
        )
    if not all(isinstance(value, str) and value for value in data.values()):
        raise SourceError(f"--mqtt-auth {path}: every value must be a non-empty string")
    if "password" in data and mode & stat.S_IROTH:
        get_logger("mqtt").warning(
            "mqtt_auth_world_readable", path=str(path), detail="chmod o-r it: it holds a password"
        )
    if "password" in data and "username" not in data:
        raise SourceError(f"--mqtt-auth {path}: a password needs its username")
    if ("cert_file" in data) != ("key_file" in data):
        raise SourceError(f"--mqtt-auth {path}: a client certificate needs cert_file and key_file")

    def file(key: str) -> Path | None:
        return path.parent / data[key] if key in data else None

    return MqttAuth(
        username=data.get("username"),
        password=data.get("password"),
        ca_file=file("ca_file"),
        cert_file=file("cert_file"),
        key_file=file("key_file"),
    )


def tls_context(auth: MqttAuth) -> ssl.SSLContext:
    """The broker's certificate checked against ``ca_file`` (the system's CAs without one)."""
    try:
        context = ssl.create_default_context(
            cafile=str(auth.ca_file) if auth.ca_file is not None else None
        )
        if auth.cert_file is not None and auth.key_file is not None:
            context.load_cert_chain(str(auth.cert_file), str(auth.key_file))
    except (OSError, ssl.SSLError) as exc:
        raise SourceError(
            f"cannot load the MQTT TLS files ({auth.ca_file}, {auth.cert_file}): {exc}: check "
            "ca_file, cert_file and key_file in --mqtt-auth"
        ) from None
    return context


@dataclass(frozen=True, slots=True)
class MqttConfig:
    target: MqttTarget
    vehicle_id: str
    auth: MqttAuth = MqttAuth()
    queue_size: int = DEFAULT_QUEUE_SIZE
    backoff: Backoff = MQTT_BACKOFF


@dataclass(frozen=True, slots=True)
class _Line:
    seq: int
    payload: bytes


class MqttPublisher:
    """The event sink (``publish``, from any thread) and the task that sends (``run``)."""

    def __init__(self, config: MqttConfig) -> None:
        self._aiomqtt = require_aiomqtt()
        if config.queue_size <= 0:
            raise SourceError(f"--mqtt-queue must be positive, got {config.queue_size}")
        if config.target.tls:
            self._tls: ssl.SSLContext | None = tls_context(config.auth)
        elif config.auth.ca_file is not None or config.auth.cert_file is not None:
            raise SourceError(
                "--mqtt-auth gives TLS files but the URL is mqtt://: use mqtts:// for TLS"
            )
        else:
            self._tls = None
        self.config = config
        self.events_topic = config.target.topic(config.vehicle_id, "events")
        self.state_topic = config.target.topic(config.vehicle_id, "state")
        target = config.target
        self.log = get_logger("mqtt", broker=f"{target.host}:{target.port}", tls=target.tls)
        if config.auth.password is not None and not target.tls:
            self.log.warning(
                "mqtt_password_in_clear",
                detail="the password crosses the network unencrypted: use mqtts://",
            )
        self._lock = threading.Lock()
        self._queue: deque[_Line] = deque()
        self._state: _Line | None = None  # the latest state event, until the broker has it
        # On this connection: the queue's lines handed to the client and not yet acknowledged
        # (never the ones dropped), the latest seq handed over, and the state line handed over.
        self._inflight: set[int] = set()
        self._sent_upto = 0
        self._state_on_wire: _Line | None = None
        self._send_error: BaseException | None = None
        self._seq = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._wake: asyncio.Event | None = None
        self._attempt = 0  # failed connections since a message last went through
        self.connected = False
        self.sent = 0  # acknowledged by the broker, the retained state included
        self.dropped = 0  # dropped from a full queue, never sent
        self.connects = 0
        self.failures = 0  # connections refused, failed or lost

    @property
    def queued(self) -> int:
        with self._lock:
            return len(self._queue) + (self._state is not None)

    # -- the sink (any thread) ------------------------------------------------------------

    def publish(self, event: Event) -> None:
        self.publish_line(event.to_json().encode(), state=isinstance(event, IntegrityState))

    def publish_line(self, payload: bytes, *, state: bool) -> None:
        """An event already in JSON (the bridge's lines from the alert socket, without their
        newline); ``state``: it is a ``state`` event, also retained on .../state."""
        with self._lock:
            self._seq += 1
            line = _Line(self._seq, payload)
            if state:
                self._state = line
            if len(self._queue) >= self.config.queue_size:
                self._drop_oldest()
            self._queue.append(line)
            loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            if threading.get_ident() == self._loop_thread:
                wake.set()
            else:
                with contextlib.suppress(RuntimeError):  # the loop already closed: nothing to wake
                    loop.call_soon_threadsafe(wake.set)

    def _drop_oldest(self) -> None:
        # The line on the wire stays: it may be acknowledged, and must then be taken off, not lost.
        index = next((i for i, line in enumerate(self._queue) if line.seq not in self._inflight), 0)
        del self._queue[index]
        self.dropped += 1
        if worth_logging(self.dropped):
            self.log.warning(
                "mqtt_events_dropped", dropped=self.dropped, queue=self.config.queue_size
            )

    def close(self) -> None:
        pass

    # -- the sender (its loop) ------------------------------------------------------------

    def _next(self) -> tuple[_Line, str, bool] | None:
        """What to send now: the latest state first (the newest news), then the oldest line not
        yet handed over on this connection."""
        with self._lock:
            if self._state is not None and self._state is not self._state_on_wire:
                self._state_on_wire = self._state
                return self._state, self.state_topic, True
            for line in self._queue:  # the lines on the wire lead: at most MAX_IN_FLIGHT
                if line.seq > self._sent_upto:
                    self._sent_upto = line.seq
                    self._inflight.add(line.seq)
                    return line, self.events_topic, False
            return None

    def _acknowledged(self, line: _Line, retained: bool) -> None:
        with self._lock:
            self.sent += 1
            if retained:
                if self._state is line:
                    self._state = None
                return
            self._inflight.discard(line.seq)
            if self._queue and self._queue[0] is line:
                self._queue.popleft()
            elif line in self._queue:  # acknowledged out of order, or behind a dropped line
                self._queue.remove(line)

    def _connection_ended(self) -> None:
        """What was on the wire unacknowledged goes again, from the queue's head, next time."""
        with self._lock:
            self._inflight.clear()
            self._sent_upto = 0
            self._state_on_wire = None
            self._send_error = None

    async def run(self) -> NoReturn:
        """Connect, send, and reconnect with backoff; until cancelled."""
        aiomqtt = self._aiomqtt
        with self._lock:
            self._loop = asyncio.get_running_loop()
            self._loop_thread = threading.get_ident()
            self._wake = asyncio.Event()
        auth, target = self.config.auth, self.config.target
        self._attempt = 0
        down_since: float | None = None
        while True:
            try:
                async with aiomqtt.Client(
                    target.host,
                    target.port,
                    username=auth.username,
                    password=auth.password,
                    tls_context=self._tls,
                    keepalive=KEEPALIVE_S,
                    timeout=PUBLISH_TIMEOUT_S,
                ) as client:
                    # aiomqtt warns past 10 calls awaiting their answer; ours are up to the window.
                    client.pending_calls_threshold = MAX_IN_FLIGHT + 1
                    self.connected = True
                    self.connects += 1
                    self.log.info(
                        "mqtt_up",
                        topic=self.events_topic,
                        queued=self.queued,
                        down_s=None
                        if down_since is None
                        else round(time.monotonic() - down_since, 1),
                    )
                    down_since = None
                    await self._serve(client)
            except (aiomqtt.MqttError, OSError) as exc:
                self.failures += 1
                if down_since is None:
                    down_since = time.monotonic()
                if self.connected or worth_logging(self.failures):
                    self.log.warning(
                        "mqtt_down" if self.connected else "mqtt_connect_failed",
                        error=str(exc),
                        failures=self.failures,
                        queued=self.queued,
                        retry_s=self.config.backoff.delay_s(self._attempt),
                    )
            finally:
                self.connected = False
                self._connection_ended()
            await asyncio.sleep(self.config.backoff.delay_s(self._attempt))
            self._attempt += 1

    async def _serve(self, client: Any) -> NoReturn:
        """Send until the connection fails. A watcher on the client's (empty) message stream
        sees a connection lost while there is nothing to send, which no publish would."""
        sender = asyncio.create_task(self._send_all(client), name="mqtt send")
        watcher = asyncio.create_task(self._watch(client), name="mqtt watch")
        try:
            done, _ = await asyncio.wait({sender, watcher}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (sender, watcher):
                task.cancel()
            await asyncio.gather(sender, watcher, return_exceptions=True)
        for task in done:
            task.result()  # the MqttError that ended the connection
        raise self._aiomqtt.MqttError("the connection ended")

    @staticmethod
    async def _watch(client: Any) -> None:
        async for _ in client.messages:  # nothing is subscribed: this only ends, on a disconnect
            pass

    async def _send_all(self, client: Any) -> NoReturn:
        """Up to MAX_IN_FLIGHT lines awaiting their PUBACK at once, handed over in order: one
        round trip per line would hold a cellular link to a few lines a second."""
        window = asyncio.Semaphore(MAX_IN_FLIGHT)
        publishing: set[asyncio.Task[None]] = set()
        try:
            while True:
                await window.acquire()
                line, topic, retained = await self._wait_next()
                task = asyncio.create_task(self._publish_one(client, window, line, topic, retained))
                publishing.add(task)
                task.add_done_callback(publishing.discard)
        finally:
            for task in publishing:
                task.cancel()
            await asyncio.gather(*publishing, return_exceptions=True)

    async def _wait_next(self) -> tuple[_Line, str, bool]:
        assert self._wake is not None
        while True:
            self._wake.clear()  # before the look: a line put on after it sets it again
            if self._send_error is not None:
                raise self._send_error
            item = self._next()
            if item is not None:
                return item
            await self._wake.wait()

    async def _publish_one(
        self, client: Any, window: asyncio.Semaphore, line: _Line, topic: str, retained: bool
    ) -> None:
        try:
            await client.publish(topic, line.payload, qos=1, retain=retained)
        except Exception as exc:  # the connection's end: the sender raises it
            if self._send_error is None:
                self._send_error = exc
            if self._wake is not None:
                self._wake.set()
        else:
            self._acknowledged(line, retained)
            self._attempt = 0  # a message went through: the next outage backs off from the start
        finally:
            window.release()

    async def flush(self, timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S) -> bool:
        """Wait until the broker has every queued line (True), or ``timeout_s`` (False)."""
        deadline = time.monotonic() + timeout_s
        while self.queued:
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    def stats(self) -> dict[str, int]:
        """The counters for the daemon's status and summary."""
        return {
            "mqtt_sent": self.sent,
            "mqtt_dropped": self.dropped,
            "mqtt_connects": self.connects,
            "mqtt_failures": self.failures,
        }


class MqttThread:
    """The publisher on a thread with its own asyncio loop: for replay, which has no loop.

    ``close`` gives the broker up to a timeout for what is still queued, then stops the thread,
    and says what was left unsent.
    """

    def __init__(self, publisher: MqttPublisher) -> None:
        self.publisher = publisher
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task[NoReturn] | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="mqtt", daemon=True)

    def start(self) -> None:
        self._thread.start()
        self._ready.wait()

    def _main(self) -> None:
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.create_task(self.publisher.run(), name="mqtt")
        self._ready.set()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # a bug here must not end the replay: the events file is whole
            self.publisher.log.error("mqtt_publisher_failed", error=repr(exc))

    def publish(self, event: Event) -> None:
        self.publisher.publish(event)

    def _call(self, coroutine: Coroutine[Any, Any, Any], timeout_s: float) -> Any:
        assert self._loop is not None
        future = asyncio.run_coroutine_threadsafe(coroutine, self._loop)
        return future.result(timeout_s)

    def close(self, timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S) -> bool:
        """Flush for up to ``timeout_s`` and stop; True if the broker got everything."""
        if self._loop is None or self._task is None or not self._thread.is_alive():
            return not self.publisher.queued  # never started, or the publisher failed (logged)
        flushed = bool(self._call(self.publisher.flush(timeout_s), timeout_s + 1.0))
        self._loop.call_soon_threadsafe(self._task.cancel)
        # A connect in progress runs in a worker thread (aiomqtt); it is not waited for.
        self._thread.join(timeout=1.0)
        return flushed
