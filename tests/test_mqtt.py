"""MQTT out against a real mosquitto, started per test on a free port with its config in tmp.

The messages are read back with paho-mqtt's own client, not ours. Without mosquitto the broker
tests skip, unless in CI (``conftest.services_required``), where they fail.
"""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import paho.mqtt.client as paho
import pytest

from canspoofd.errors import CanspoofdError, SourceError
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.backoff import Backoff
from canspoofd.model.events import Event, IntegrityState, Started, Summary
from canspoofd.sinks import mqtt as mqtt_module
from canspoofd.sinks.mqtt import (
    DEFAULT_PREFIX,
    MqttAuth,
    MqttConfig,
    MqttPublisher,
    MqttTarget,
    MqttThread,
    check_vehicle_id,
    default_vehicle_id,
    load_mqtt_auth,
    parse_mqtt_url,
)
from conftest import FIXTURES, PROFILES, free_port, service_binary
from test_daemon_live import Pty, StraightDrive, fast_profile

CANSPOOFD = Path(sys.executable).with_name("canspoofd")
# Short waits: the broker comes and goes within a test.
QUICK = Backoff(initial_s=0.05, max_s=0.2)
WAIT_S = 20.0


def service(name: str) -> str:
    return service_binary(name, "mosquitto")


class Broker:
    """A mosquitto of the test's own: ``start`` waits until it accepts connections."""

    def __init__(self, tmp: Path, *, conf: str = "", port: int | None = None) -> None:
        self.binary = service("mosquitto")
        self.tmp = tmp
        self.port = port or free_port()
        self.conf = conf
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = tmp / f"mosquitto-{self.port}.log"

    def start(self) -> Broker:
        path = self.tmp / f"mosquitto-{self.port}.conf"
        # As root, mosquitto would drop to its own user, who cannot write the test's tmp.
        path.write_text(f"listener {self.port} 127.0.0.1\nuser {getpass.getuser()}\n{self.conf}\n")
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [self.binary, "-c", str(path)], stdout=log, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + WAIT_S
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"mosquitto exited: {self.log.read_text()}")
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port)):
                return self
            if time.monotonic() > deadline:
                raise AssertionError(f"mosquitto not listening: {self.log.read_text()}")
            time.sleep(0.02)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: mosquitto saves its persistence file on the way out
            self.proc.wait(10)
        self.proc = None


@pytest.fixture
def make_broker(tmp_path):
    """Brokers for the test, each stopped at its end whatever the test did."""
    made: list[Broker] = []

    def make(conf: str) -> Broker:
        made.append(Broker(tmp_path, conf=conf))
        return made[-1]

    yield make
    for broker in made:
        broker.stop()


@pytest.fixture
def broker(make_broker):
    return make_broker("allow_anonymous true").start()


class Subscriber:
    """paho-mqtt's client on ``topic``: every message as (topic, payload, retained)."""

    def __init__(
        self,
        port: int,
        topic: str,
        *,
        client_id: str = "",
        clean: bool = True,
        auth: tuple[str, str] | None = None,
    ) -> None:
        self.messages: list[tuple[str, bytes, bool]] = []
        self.qos: set[int] = set()  # as delivered: the lower of the publisher's and ours (1)
        self.topic = topic
        self._subscribed = threading.Event()
        self.client = paho.Client(
            paho.CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=clean
        )
        if auth is not None:
            self.client.username_pw_set(*auth)

        def on_message(_client: object, _userdata: object, message: paho.MQTTMessage) -> None:
            self.messages.append((message.topic, message.payload, bool(message.retain)))
            self.qos.add(message.qos)

        self.client.on_message = on_message
        self.client.on_subscribe = lambda *_: self._subscribed.set()
        self.client.on_connect = lambda c, *_: c.subscribe(topic, qos=1)
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()
        assert self._subscribed.wait(WAIT_S), "no SUBACK"

    def payloads(self, topic: str) -> list[bytes]:
        return [payload for t, payload, _ in list(self.messages) if t == topic]

    def wait_for(self, predicate, what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.01)

    def retained(self, state_topic: str) -> list[bytes]:
        """What the broker retains on ``state_topic``, if anything: a retained message reaches a
        new subscription right after its SUBACK, so before a marker published after it."""
        marker = f"{state_topic}-marker-{uuid.uuid4().hex}"
        self.client.publish(marker, b"marker", qos=1)
        self.wait_for(lambda: any(t == marker for t, _, _ in self.messages), "the marker")
        got: list[bytes] = []
        for topic, payload, retained in list(self.messages):
            if topic == marker:
                return got
            if topic == state_topic and retained:
                got.append(payload)
        return got

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


NO_AUTH = MqttAuth()


def publisher(port: int, *, queue_size: int = 1000, auth: MqttAuth = NO_AUTH, tls=False):
    target = MqttTarget(host="127.0.0.1", port=port, prefix="fleet/test", tls=tls)
    return MqttPublisher(
        MqttConfig(target, "car-1", auth=auth, queue_size=queue_size, backoff=QUICK)
    )


EVENTS_TOPIC, STATE_TOPIC = "fleet/test/car-1/events", "fleet/test/car-1/state"


# -- the URL, the auth file, the vehicle id ------------------------------------------------------


@pytest.mark.parametrize(
    "url, expected",
    [
        ("mqtt://broker", MqttTarget("broker", 1883, DEFAULT_PREFIX, tls=False)),
        ("mqtts://broker.example", MqttTarget("broker.example", 8883, DEFAULT_PREFIX, tls=True)),
        ("mqtt://10.0.0.2:1884/fleet/eu/", MqttTarget("10.0.0.2", 1884, "fleet/eu", tls=False)),
        ("mqtt://[::1]:1883/x", MqttTarget("::1", 1883, "x", tls=False)),
    ],
)
def test_the_url_gives_host_port_prefix_and_tls(url, expected):
    assert parse_mqtt_url(url) == expected
    assert expected.topic("car-1", "state") == f"{expected.prefix}/car-1/state"


@pytest.mark.parametrize(
    "url, says",
    [
        ("tcp://broker", "mqtt:// or mqtts://"),
        ("mqtt://user:secret@broker", "--mqtt-auth FILE"),
        ("mqtt://broker:99999", "port from 1 to 65535"),
        ("mqtt:///fleet", "give a host"),
        ("mqtt://broker/fleet/#", "plain topic levels"),
        ("mqtt://broker/a//b", "plain topic levels"),
    ],
)
def test_a_bad_url_says_what_to_write(url, says):
    with pytest.raises(SourceError, match="--mqtt") as error:
        parse_mqtt_url(url)
    assert says in str(error.value)
    assert "secret" not in str(error.value)


@pytest.mark.parametrize("vehicle_id", ["", "a/b", "car+", "car#1", "tab\tid"])
def test_a_vehicle_id_must_be_one_topic_level(vehicle_id):
    with pytest.raises(SourceError, match="one printable MQTT topic level"):
        check_vehicle_id(vehicle_id)
    assert check_vehicle_id("4f1c0ffee") == "4f1c0ffee"


def test_the_vehicle_id_is_the_machine_id_else_the_hostname(tmp_path, monkeypatch):
    machine_id = tmp_path / "machine-id"
    machine_id.write_text("4f1c0ffee0ddba11\n")
    monkeypatch.setattr(mqtt_module, "MACHINE_ID", machine_id)
    assert default_vehicle_id() == "4f1c0ffee0ddba11"
    machine_id.write_text("")
    assert default_vehicle_id() == socket.gethostname()
    machine_id.unlink()
    assert default_vehicle_id() == socket.gethostname()


def test_the_auth_file_takes_its_keys_and_refuses_others(tmp_path):
    path = tmp_path / "mqtt.toml"
    path.write_text('username = "car"\npassword = "pw"\nca_file = "ca.pem"\n')
    auth = load_mqtt_auth(path)
    assert (auth.username, auth.password, auth.ca_file) == ("car", "pw", tmp_path / "ca.pem")
    assert "pw" not in repr(auth)
    for text, says in [
        ('user = "car"\n', "unknown keys user"),
        ('password = "pw"\n', "a password needs its username"),
        ('username = "car"\ncert_file = "c.pem"\n', "cert_file and key_file"),
        ('username = ""\n', "non-empty string"),
        ("username = [", "not valid TOML"),
    ]:
        path.write_text(text)
        with pytest.raises(SourceError, match=says):
            load_mqtt_auth(path)
    with pytest.raises(SourceError, match="cannot read --mqtt-auth"):
        load_mqtt_auth(tmp_path / "absent.toml")


def test_tls_files_on_a_plain_url_are_refused(tmp_path):
    with pytest.raises(SourceError, match="use mqtts://"):
        publisher(1883, auth=MqttAuth(ca_file=tmp_path / "ca.pem"))


def test_without_aiomqtt_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "aiomqtt", None)  # what `import aiomqtt` meets uninstalled
    with pytest.raises(CanspoofdError, match=r"pip install 'canspoofd\[mqtt\]'"):
        publisher(1883)


# -- a real broker -------------------------------------------------------------------------------


def test_every_event_arrives_in_order_and_the_latest_state_is_retained(broker):
    subscriber = Subscriber(broker.port, "fleet/test/#")
    events: list[Event] = [
        Started(time=1.0, vehicle="demo"),
        IntegrityState(time=2.0, state="OK"),
        *(Started(time=3.0 + n) for n in range(50)),
        IntegrityState(time=60.0, state="DETECTED", previous="OK"),
        Summary(time=61.0, counts={"fixes": 3}),
    ]
    thread = MqttThread(publisher(broker.port))
    thread.start()
    for event in events:
        thread.publish(event)
    assert thread.close(WAIT_S)
    expected = [event.to_json().encode() for event in events]
    subscriber.wait_for(lambda: len(subscriber.payloads(EVENTS_TOPIC)) == len(events), "events")
    assert subscriber.payloads(EVENTS_TOPIC) == expected
    assert subscriber.qos == {1}  # published at QoS 1 (QoS 0 would arrive as 0)
    subscriber.close()
    # A dashboard subscribing afterwards learns the latest state at once, and only it.
    late = Subscriber(broker.port, "fleet/test/#")
    assert late.retained(STATE_TOPIC) == [expected[-2]]
    late.close()
    stats = thread.publisher.stats()
    assert stats["mqtt_dropped"] == 0 and stats["mqtt_connects"] == 1
    # Every event, and the retained state once or twice (the first may be overtaken).
    assert len(events) + 1 <= stats["mqtt_sent"] <= len(events) + 2


def test_a_broker_down_at_start_gets_the_queue_when_it_comes_up(make_broker, tmp_path):
    """The fleet's subscriber holds a persistent session, so the broker keeps what arrives while
    it is away: what canspoofd held in its bounded queue is then all there is to compare."""
    broker = make_broker(
        f"allow_anonymous true\npersistence true\npersistence_location {tmp_path}/"
    )
    broker.start()
    session = Subscriber(broker.port, "fleet/test/#", client_id="fleet-backend", clean=False)
    session.close()
    broker.stop()
    queue_size = 20
    events: list[Event] = [
        IntegrityState(time=0.0, state="SUSPECT"),
        *(Started(time=float(n)) for n in range(1, 50)),
    ]
    mqtt = publisher(broker.port, queue_size=queue_size)
    thread = MqttThread(mqtt)
    thread.start()
    for event in events:
        thread.publish(event)
    wait_until(lambda: mqtt.failures >= 2, "connection attempts to a broker that is down")
    assert mqtt.dropped == len(events) - queue_size  # the oldest, counted
    broker.start()
    assert thread.close(WAIT_S)
    broker_stats = mqtt.stats()
    broker.stop()
    broker.start()  # and the broker itself kept them across a restart: QoS 1 all the way
    back = Subscriber(broker.port, "fleet/test/#", client_id="fleet-backend", clean=False)
    tail = [event.to_json().encode() for event in events[-queue_size:]]
    back.wait_for(lambda: len(back.payloads(EVENTS_TOPIC)) >= queue_size, "the queued events")
    assert back.payloads(EVENTS_TOPIC) == tail
    # The state event was dropped from the queue, but the latest state is kept apart (and comes
    # twice here: queued for the session, and retained for its new subscription).
    assert set(back.payloads(STATE_TOPIC)) == {events[0].to_json().encode()}
    assert back.retained(STATE_TOPIC) == [events[0].to_json().encode()]
    back.close()
    assert broker_stats["mqtt_sent"] == queue_size + 1
    assert broker_stats["mqtt_connects"] == 1 and broker_stats["mqtt_failures"] >= 2


def test_a_broker_lost_mid_run_is_seen_while_idle_and_gets_the_rest_when_back(
    make_broker, tmp_path
):
    broker = make_broker(
        f"allow_anonymous true\npersistence true\npersistence_location {tmp_path}/"
    )
    broker.start()
    session = Subscriber(broker.port, "fleet/test/#", client_id="fleet-backend", clean=False)
    session.close()
    mqtt = publisher(broker.port)
    thread = MqttThread(mqtt)
    thread.start()
    events = [Started(time=float(n)) for n in range(6)]
    thread.publish(events[0])
    wait_until(lambda: mqtt.sent == 1, "the first event acknowledged")
    broker.stop()
    # Nothing to send, yet the loss is seen: the gauge and the status line say "down".
    wait_until(lambda: not mqtt.connected and mqtt.failures >= 1, "the loss seen while idle")
    for event in events[1:]:
        thread.publish(event)
    broker.start()
    assert thread.close(WAIT_S)
    assert mqtt.connects == 2 and mqtt.dropped == 0
    back = Subscriber(broker.port, "fleet/test/#", client_id="fleet-backend", clean=False)
    back.wait_for(lambda: len(back.payloads(EVENTS_TOPIC)) >= len(events), "every event")
    assert back.payloads(EVENTS_TOPIC) == [event.to_json().encode() for event in events]
    back.close()


def wait_until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_a_password_protected_broker_takes_the_auth_file_and_refuses_a_wrong_one(
    make_broker, tmp_path
):
    passwd = tmp_path / "passwd"
    subprocess.run(
        [service("mosquitto_passwd"), "-b", "-c", str(passwd), "car-1", "s3cret"],
        check=True,
        capture_output=True,
    )
    broker = make_broker(f"allow_anonymous false\npassword_file {passwd}").start()
    subscriber = Subscriber(broker.port, "fleet/test/#", auth=("car-1", "s3cret"))
    auth_file = tmp_path / "mqtt.toml"
    auth_file.write_text('username = "car-1"\npassword = "s3cret"\n')
    good = MqttThread(publisher(broker.port, auth=load_mqtt_auth(auth_file)))
    good.start()
    good.publish(Started(time=1.0))
    assert good.close(WAIT_S)
    subscriber.wait_for(lambda: subscriber.payloads(EVENTS_TOPIC), "the event")
    auth_file.write_text('username = "car-1"\npassword = "wrong"\n')
    bad = MqttThread(publisher(broker.port, auth=load_mqtt_auth(auth_file)))
    bad.start()
    bad.publish(Started(time=2.0))
    wait_until(lambda: bad.publisher.failures >= 2, "refusals")
    assert not bad.close(0.0)
    assert bad.publisher.connects == 0 and bad.publisher.queued == 1
    assert subscriber.payloads(EVENTS_TOPIC) == [Started(time=1.0).to_json().encode()]
    subscriber.close()


def test_mqtts_checks_the_brokers_certificate_against_the_auth_files_ca(make_broker, tmp_path):
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed: no certificates to test TLS with")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=tmp_path)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=test ca",
        "-keyout", "ca.key", "-out", "ca.pem")  # fmt: skip
    run("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout",
        "server.key", "-out", "server.csr")  # fmt: skip
    (tmp_path / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-days", "2", "-extfile", "ext.cnf", "-out", "server.pem")  # fmt: skip
    broker = make_broker(
        f"allow_anonymous true\ncafile {tmp_path}/ca.pem\ncertfile {tmp_path}/server.pem\n"
        f"keyfile {tmp_path}/server.key"
    ).start()
    (tmp_path / "mqtt.toml").write_text('ca_file = "ca.pem"\n')
    auth = load_mqtt_auth(tmp_path / "mqtt.toml")
    good = MqttThread(publisher(broker.port, auth=auth, tls=True))
    good.start()
    good.publish(Started(time=1.0))
    assert good.close(WAIT_S) and good.publisher.sent == 1
    # The system's CAs do not know the test's: the broker is not trusted, nothing is sent.
    untrusted = MqttThread(publisher(broker.port, tls=True))
    untrusted.start()
    untrusted.publish(Started(time=2.0))
    wait_until(lambda: untrusted.publisher.failures >= 1, "a refused certificate")
    assert not untrusted.close(0.0) and untrusted.publisher.sent == 0


# -- the commands ----------------------------------------------------------------------------------


def replay_command(events: Path, *extra: str) -> list[str]:
    return [
        str(CANSPOOFD),
        "replay",
        "--can",
        str(FIXTURES / "attack_jump.log"),
        "--gps",
        str(FIXTURES / "attack_jump.nmea"),
        "--profile",
        str(PROFILES / "demo.toml"),
        "--positions",
        "--quiet",
        "--events",
        str(events),
        *extra,
    ]


@pytest.mark.slow
def test_a_replay_with_mqtt_delivers_every_event_in_order_and_the_retained_state(broker, tmp_path):
    subscriber = Subscriber(broker.port, "fleet/#")
    events = tmp_path / "events.jsonl"
    result = subprocess.run(
        replay_command(
            events, "--mqtt", f"mqtt://127.0.0.1:{broker.port}/fleet", "--vehicle-id", "car-9"
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    lines = [line.encode() for line in events.read_text().splitlines()]
    assert len(lines) > 300  # positions, an alarm, the states, the summary
    subscriber.wait_for(lambda: len(subscriber.payloads("fleet/car-9/events")) >= len(lines), "all")
    assert subscriber.payloads("fleet/car-9/events") == lines
    subscriber.close()
    states = [line for line in lines if json.loads(line)["event"] == "state"]
    late = Subscriber(broker.port, "fleet/#")
    assert late.retained("fleet/car-9/state") == states[-1:]
    late.close()
    assert "mqtt_done" in result.stderr and "mqtt_dropped=0" in result.stderr


@pytest.mark.slow
def test_a_dead_broker_never_delays_the_replays_events_file(tmp_path):
    """The events file is complete while the publisher still retries a broker nobody runs (its
    flush timeout far away), and it is the file a replay without --mqtt writes."""
    plain = tmp_path / "plain.jsonl"
    subprocess.run(replay_command(plain), check=True, capture_output=True, timeout=300)
    with_mqtt = tmp_path / "mqtt.jsonl"
    process = subprocess.Popen(
        replay_command(
            with_mqtt, "--mqtt", f"mqtt://127.0.0.1:{free_port()}", "--mqtt-flush-timeout", "600"
        ),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        while not (with_mqtt.exists() and '"event":"summary"' in with_mqtt.read_text()):
            assert process.poll() is None, process.stderr.read() if process.stderr else ""
            assert time.monotonic() < deadline, "the replay did not finish"
            time.sleep(0.05)
        assert process.poll() is None  # still waiting on the broker: the file did not
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(30)
    assert with_mqtt.read_text() == plain.read_text()


def drive_the_daemon(tmp_path: Path, url: str, *, flush_timeout_s: float = 5.0):
    """The live daemon on a virtual bus and a pty, publishing to ``url``, until GPS jumps 100 m
    and the alarm is out; its summary and its events file's lines."""
    profile = fast_profile()
    pty = Pty()
    iface = f"mqtt-{uuid.uuid4().hex[:8]}"
    events = tmp_path / "events.jsonl"
    config = DaemonConfig(
        profile=profile,
        iface=iface,
        gps=pty.name,
        can_interface="virtual",
        alert_socket=None,
        events_path=events,
        log_events=False,
        mqtt=MqttConfig(parse_mqtt_url(url), "car-7", backoff=QUICK),
        mqtt_flush_timeout_s=flush_timeout_s,
    )

    async def main() -> Summary:
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        with can.Bus(interface="virtual", channel=iface) as sender:
            await StraightDrive(sender, profile, pty.write).drive_until_alarm(daemon)
        stop.set()
        return await asyncio.wait_for(run, 20)

    try:
        summary = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        pty.close()
    lines = [line.encode() for line in events.read_text().splitlines()]
    kinds = [json.loads(line)["event"] for line in lines]
    assert kinds[0] == "started" and "spoofing_detected" in kinds and kinds[-1] == "summary"
    return summary, lines


def test_the_daemon_publishes_what_it_writes_to_its_events_file(broker, tmp_path):
    subscriber = Subscriber(broker.port, "fleet/#")
    summary, lines = drive_the_daemon(tmp_path, f"mqtt://127.0.0.1:{broker.port}/fleet")
    subscriber.wait_for(lambda: len(subscriber.payloads("fleet/car-7/events")) >= len(lines), "all")
    assert subscriber.payloads("fleet/car-7/events") == lines
    subscriber.close()
    # Counted when the summary is made: before the last acknowledgements, and its own; each state
    # event is sent twice at most (on .../events and, retained, on .../state).
    states = sum(json.loads(line)["event"] == "state" for line in lines)
    assert 1 <= summary.counts["mqtt_sent"] < len(lines) + states
    assert summary.counts["mqtt_dropped"] == 0
    assert summary.counts["mqtt_connects"] == 1


def test_a_dead_broker_costs_the_daemon_no_detection(tmp_path):
    # The events file holds the alarm and the summary (drive_the_daemon checks it).
    summary, _ = drive_the_daemon(
        tmp_path, f"mqtt://127.0.0.1:{free_port()}/fleet", flush_timeout_s=0.2
    )
    assert summary.counts["alerts"] >= 1
    assert summary.counts["mqtt_sent"] == 0 and summary.counts["mqtt_connects"] == 0
    assert summary.counts["mqtt_failures"] >= 1 and summary.counts["mqtt_dropped"] == 0
