"""canspoofd bridge: the daemon's alert socket to a real mosquitto, the bridge a child process.

The daemon runs in-process (a python-can virtual bus and a pty, as in test_mqtt), with its alert
socket in the test's tmp; the messages are read back with paho-mqtt's client. The unit files are
checked with ``systemd-analyze`` where it is installed, else by their keys.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import can
import pytest

from canspoofd.cli import main
from canspoofd.commands.bridge import credential_auth_file
from canspoofd.live.bridge import Bridge, BridgeConfig, event_kind
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.backoff import Backoff
from canspoofd.model.events import Event, IntegrityState, Started
from canspoofd.sinks.alert_socket import AlertSocketServer
from canspoofd.sinks.mqtt import MqttConfig, parse_mqtt_url
from conftest import REPO, free_port, wait_for
from test_daemon_live import Pty, StraightDrive, fast_profile
from test_mqtt import CANSPOOFD, QUICK, WAIT_S, Broker, Subscriber

SYSTEMD = REPO / "systemd"
EVENTS_TOPIC, STATE_TOPIC = "fleet/car-7/events", "fleet/car-7/state"
PERSISTENT = "allow_anonymous true\npersistence true\npersistence_location {tmp}/"


@pytest.fixture
def brokers(tmp_path):
    made: list[Broker] = []

    def make(conf: str = "allow_anonymous true", port: int | None = None) -> Broker:
        made.append(Broker(tmp_path, conf=conf.format(tmp=tmp_path), port=port))
        return made[-1]

    yield make
    for broker in made:
        broker.stop()


class BridgeProcess:
    """``canspoofd bridge`` as a child process; its JSON log in a file."""

    def __init__(self, tmp: Path, socket_path: Path, broker_port: int) -> None:
        self.log = tmp / f"bridge-{uuid.uuid4().hex[:6]}.log"
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                [
                    str(CANSPOOFD),
                    "bridge",
                    "--alert-socket",
                    str(socket_path),
                    "--mqtt",
                    f"mqtt://127.0.0.1:{broker_port}/fleet",
                    "--vehicle-id",
                    "car-7",
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
            )

    def records(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines() if line]

    def wait_for_log(self, event: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not any(r["event"] == event for r in self.records()):
            assert self.proc.poll() is None, self.log.read_text()
            assert time.monotonic() < deadline, f"no {event} in {self.log.read_text()}"
            time.sleep(0.02)

    def stop(self) -> dict:
        """SIGTERM; the ``bridge_stopped`` line's counts."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(30) == 0, self.log.read_text()
        (stopped,) = [r for r in self.records() if r["event"] == "bridge_stopped"]
        return stopped


def drive(tmp_path: Path, socket_path: Path, name: str) -> list[bytes]:
    """A daemon on ``socket_path``, once a client (the bridge) is connected: driven until GPS
    jumps 100 m and the alarm is out, then stopped; its events file's lines."""
    profile = fast_profile()
    pty = Pty()
    iface = f"bridge-{uuid.uuid4().hex[:8]}"
    events = tmp_path / f"{name}.jsonl"
    config = DaemonConfig(
        profile=profile,
        iface=iface,
        gps=pty.name,
        can_interface="virtual",
        alert_socket=socket_path,
        events_path=events,
        log_events=False,
    )

    async def main() -> None:
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        await wait_for(
            lambda: daemon.alerts is not None and daemon.alerts.clients >= 1, WAIT_S, "the bridge"
        )
        with can.Bus(interface="virtual", channel=iface) as sender:
            await StraightDrive(sender, profile, pty.write).drive_until_alarm(daemon)
        stop.set()
        summary = await asyncio.wait_for(run, 20)
        assert summary.counts["alert_events_dropped"] == 0

    try:
        asyncio.run(asyncio.wait_for(main(), 90))
    finally:
        pty.close()
    lines = [line.encode() for line in events.read_text().splitlines()]
    kinds = [json.loads(line)["event"] for line in lines]
    assert kinds[0] == "started" and "state" in kinds and kinds[-1] == "summary", kinds
    return lines


def states(lines: list[bytes]) -> list[bytes]:
    return [line for line in lines if event_kind(line) == IntegrityState.kind]


# -- the bridge and the daemon, end to end ------------------------------------------------------


@pytest.mark.slow
def test_every_event_of_the_daemon_arrives_in_order_and_the_last_state_is_retained(
    brokers, tmp_path
):
    broker = brokers().start()
    subscriber = Subscriber(broker.port, "fleet/#")
    socket_path = tmp_path / "alerts.sock"
    bridge = BridgeProcess(tmp_path, socket_path, broker.port)
    bridge.wait_for_log("daemon_not_up")  # before the daemon: it waits
    lines = drive(tmp_path, socket_path, "events")
    subscriber.wait_for(lambda: len(subscriber.payloads(EVENTS_TOPIC)) >= len(lines), "all")
    assert subscriber.payloads(EVENTS_TOPIC) == lines
    subscriber.close()
    late = Subscriber(broker.port, "fleet/#")
    assert late.retained(STATE_TOPIC) == states(lines)[-1:]
    late.close()
    stopped = bridge.stop()
    assert stopped["lines_published"] == len(lines) and stopped["bad_lines"] == 0
    assert stopped["mqtt_dropped"] == 0 and stopped["unsent"] == 0
    assert stopped["mqtt_connects"] == 1
    # The daemon was not there at the start, then it stopped: each counted, and one reconnect.
    assert stopped["daemon_reconnects"] == 1 and stopped["daemon_failures"] == 2


@pytest.mark.slow
def test_the_bridge_survives_a_daemon_restart_and_a_broker_restart(brokers, tmp_path):
    """Daemon 1's events, the broker stopped, daemon 2's events held by the bridge meanwhile,
    the broker back: a fleet backend's persistent session gets every event of both, in order."""
    broker = brokers(PERSISTENT).start()
    session = Subscriber(broker.port, "fleet/#", client_id="fleet-backend", clean=False)
    session.close()
    socket_path = tmp_path / "alerts.sock"
    bridge = BridgeProcess(tmp_path, socket_path, broker.port)
    bridge.wait_for_log("daemon_not_up")
    first = drive(tmp_path, socket_path, "first")
    broker.stop()
    second = drive(tmp_path, socket_path, "second")  # the bridge reconnects to the new daemon
    assert first[0] != second[0]  # two daemons, two started lines
    broker.start()
    back = Subscriber(broker.port, "fleet/#", client_id="fleet-backend", clean=False)
    back.wait_for(lambda: len(back.payloads(EVENTS_TOPIC)) >= len(first + second), "every event")
    assert back.payloads(EVENTS_TOPIC) == first + second
    back.close()
    late = Subscriber(broker.port, "fleet/#")  # subscribes now: the broker's retained state
    assert late.retained(STATE_TOPIC) == states(second)[-1:]
    late.close()
    stopped = bridge.stop()
    assert stopped["lines_published"] == len(first + second)
    assert stopped["mqtt_dropped"] == 0 and stopped["unsent"] == 0
    assert stopped["daemon_reconnects"] == 2  # daemon 1, absent at the start; daemon 2
    assert stopped["mqtt_connects"] == 2 and stopped["mqtt_failures"] >= 1
    up = [r for r in bridge.records() if r["event"] == "daemon_up"]
    assert len(up) == 2


# -- the bridge in-process, against the daemon's real alert socket -------------------------------


def test_lines_are_published_as_they_are_and_a_daemons_started_line_once(brokers, tmp_path):
    """A reconnect to the same daemon gets its started line again, which is not published twice;
    a new daemon's is. The bridge in-process, the daemon's alert socket and a broker real."""
    broker = brokers().start()
    subscriber = Subscriber(broker.port, "fleet/#")
    path = tmp_path / "alerts.sock"
    mqtt = MqttConfig(
        parse_mqtt_url(f"mqtt://127.0.0.1:{broker.port}/fleet"), "car-7", backoff=QUICK
    )
    bridge = Bridge(BridgeConfig(mqtt=mqtt, alert_socket=path, backoff=Backoff(0.02, 0.05)))
    started = Started(time=1.0, vehicle="demo", mode="live")
    state = IntegrityState(time=2.0, state="OK", previous="UNKNOWN", mavlink=1, reason="fix_passed")
    restarted = Started(time=3.0, vehicle="demo", mode="live")

    async def daemon_socket(*events: Event) -> AlertSocketServer:
        server = AlertSocketServer(path)
        await server.start()
        for event in events:
            server.publish(event)
        return server

    async def main() -> dict[str, int]:
        server = await daemon_socket(started)
        stop = asyncio.Event()
        serving = asyncio.create_task(bridge.serve(stop))
        await wait_for(lambda: server.clients == 1, WAIT_S, "the bridge")
        server.publish(state)
        await wait_for(lambda: bridge.published == 2, WAIT_S, "two lines")
        await server.close()  # the daemon's socket goes; the same started line comes back
        server = await daemon_socket(started)
        await wait_for(lambda: bridge.started_repeated == 1, WAIT_S, "the repeat")
        await server.close()
        server = await daemon_socket(restarted)  # a new daemon
        await wait_for(lambda: bridge.published == 3, WAIT_S, "the new daemon's started line")
        await wait_for(lambda: bridge.publisher.sent == 4, WAIT_S, "3 events and the state")
        stop.set()
        counts = await serving
        await server.close()
        return counts

    counts = asyncio.run(asyncio.wait_for(main(), 60))
    expected = [e.to_json().encode() for e in (started, state, restarted)]
    subscriber.wait_for(lambda: len(subscriber.payloads(EVENTS_TOPIC)) >= 3, "three events")
    assert subscriber.payloads(EVENTS_TOPIC) == expected
    assert subscriber.payloads(STATE_TOPIC) == [state.to_json().encode()]
    subscriber.close()
    assert counts["lines_received"] == 4 and counts["lines_published"] == 3
    assert counts["daemon_reconnects"] == 2 and counts["daemon_failures"] == 2


@pytest.mark.parametrize("line", [b"not json", b"[1, 2]", b'{"kind": "state"}', b"\xff\xfe"])
def test_a_line_that_is_not_an_event_is_counted_not_published(line, tmp_path):
    mqtt = MqttConfig(parse_mqtt_url("mqtt://127.0.0.1/fleet"), "car-7")
    bridge = Bridge(BridgeConfig(mqtt=mqtt, alert_socket=tmp_path / "alerts.sock"))
    bridge.on_line(line + b"\n")
    bridge.on_line(Started(time=1.0).to_json().encode() + b"\n")
    assert (bridge.bad_lines, bridge.published, bridge.publisher.queued) == (1, 1, 1)


def test_the_bridge_serves_the_daemons_metrics_file_as_it_stands(tmp_path):
    metrics = tmp_path / "canspoofd.prom"
    mqtt = MqttConfig(parse_mqtt_url(f"mqtt://127.0.0.1:{free_port()}/fleet"), "car-7")
    config = BridgeConfig(
        mqtt=mqtt, alert_socket=tmp_path / "alerts.sock", metrics_file=metrics, metrics_port=0
    )
    bridge = Bridge(config)

    async def get() -> bytes:
        assert bridge.metrics_server is not None and bridge.metrics_server.port is not None
        reader, writer = await asyncio.open_connection("127.0.0.1", bridge.metrics_server.port)
        writer.write(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
        reply = await reader.read()
        writer.close()
        return reply

    async def main() -> tuple[bytes, bytes]:
        stop = asyncio.Event()
        serving = asyncio.create_task(bridge.serve(stop))
        await wait_for(lambda: bridge.metrics_server is not None and bridge.metrics_server.port)
        absent = await get()
        metrics.write_text("canspoofd_frames_total 12\n")
        present = await get()
        stop.set()
        await serving
        return absent, present

    absent, present = asyncio.run(asyncio.wait_for(main(), 30))
    assert absent.startswith(b"HTTP/1.1 200") and b"cannot read" in absent
    assert b"canspoofd_frames_total" not in absent
    assert present.startswith(b"HTTP/1.1 200") and present.endswith(b"canspoofd_frames_total 12\n")
    assert bridge.metrics_read_failed == 1


@pytest.mark.parametrize(
    "args, says",
    [
        ([], "needs --mqtt URL"),
        (["--mqtt", "mqtt://b", "--metrics-port", "9100"], "both --metrics-file"),
        (["--mqtt", "tcp://b"], "mqtt:// or mqtts://"),
    ],
)
def test_bridge_option_errors_are_one_line(args, says, capsys):
    assert main(["bridge", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0]


def test_the_auth_file_defaults_to_the_units_credential(tmp_path):
    assert credential_auth_file({}) is None
    assert credential_auth_file({"CREDENTIALS_DIRECTORY": str(tmp_path)}) is None  # not loaded
    (tmp_path / "mqtt.toml").write_text('username = "car-7"\n')
    assert credential_auth_file({"CREDENTIALS_DIRECTORY": str(tmp_path)}) == str(
        tmp_path / "mqtt.toml"
    )
    assert "LoadCredential=mqtt.toml:/etc/canspoofd/mqtt.toml" in (
        (SYSTEMD / "canspoofd-bridge.service").read_text().splitlines()
    )


# -- the unit files ------------------------------------------------------------------------------


def unit(name: str) -> dict[str, dict[str, list[str]]]:
    """A unit's keys by section, each with its values in order (systemd appends repeated keys)."""
    sections: dict[str, dict[str, list[str]]] = {}
    section: dict[str, list[str]] = {}
    for raw in (SYSTEMD / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = sections.setdefault(line[1:-1], {})
            continue
        key, equals, value = line.partition("=")
        assert equals, f"{name}: {raw!r} is not KEY=VALUE"
        section.setdefault(key.strip(), []).append(value.strip())
    return sections


def families(name: str) -> set[str]:
    values = unit(name)["Service"]["RestrictAddressFamilies"]
    return {family for value in values for family in value.split()}


def test_the_detector_has_no_internet_socket_and_the_bridge_has_one():
    assert families("canspoofd.service") == {"AF_CAN", "AF_UNIX"}
    assert "IPAddressDeny=any" in (SYSTEMD / "canspoofd.service").read_text().splitlines()
    assert families("canspoofd-bridge.service") == {"AF_UNIX", "AF_INET", "AF_INET6"}


def test_the_bridge_unit_runs_after_the_detector_in_its_group():
    bridge = unit("canspoofd-bridge.service")
    assert "canspoofd.service" in bridge["Unit"]["After"][0].split()
    assert "canspoofd.service" in bridge["Unit"]["Wants"][0].split()
    service = bridge["Service"]
    assert service["DynamicUser"] == ["yes"]
    # The detector's dynamic user's group owns /run/canspoofd (0750) and the socket (0660).
    assert service["SupplementaryGroups"] == ["canspoofd"]
    detector = unit("canspoofd.service")["Service"]
    assert detector["DynamicUser"] == ["yes"] and "Group" not in detector
    assert detector["RuntimeDirectory"] == ["canspoofd"]
    assert service["ExecStart"][0].split()[:2] == ["/usr/local/bin/canspoofd", "bridge"]
    assert service["EnvironmentFile"] == ["-/etc/canspoofd/bridge.env"]
    env = (SYSTEMD / "bridge.env").read_text()
    assert "CANSPOOFD_BRIDGE_ARGS=--mqtt " in env


@pytest.mark.parametrize("name", ["canspoofd.service", "canspoofd-bridge.service"])
def test_the_units_verify(name, tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed: the keys are checked above")
    # verify checks that ExecStart='s binary exists: the unit's path, pointed at this venv's.
    for each in ("canspoofd.service", "canspoofd-bridge.service"):  # each names the other
        text = (SYSTEMD / each).read_text()
        (tmp_path / each).write_text(text.replace("/usr/local/bin/canspoofd", str(CANSPOOFD)))
    result = subprocess.run(
        [analyze, "verify", "--man=no", str(tmp_path / name)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert name not in result.stderr, result.stderr  # no warning about the unit itself
