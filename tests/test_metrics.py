"""Prometheus metrics: the text format checked by its own rules, the textfile, the HTTP endpoint,
and the counters of a replay and of the live daemon against their summaries."""

from __future__ import annotations

import asyncio
import http.client
import json
import math
import os
import re
import uuid

import can
import pytest

from canspoofd.cli import main
from canspoofd.errors import SourceError
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.events import IntegrityState, Started
from canspoofd.sinks.metrics import (
    CONTENT_TYPE,
    INTEGRITY_STATES,
    Gauge,
    MetricsServer,
    MetricsTextfile,
    Reading,
    StateTracker,
    render,
)
from conftest import FIXTURES, PROFILES, wait_for
from test_daemon_live import Pty, StraightDrive, fast_profile

NAME = re.compile(r"[a-zA-Z_:][a-zA-Z0-9_:]*")
LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\\n]|\\[\\"n])*)"')
SAMPLE = re.compile(r"(?P<name>[a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(?P<labels>.*)\})? (?P<value>\S+)")
TYPES = {"counter", "gauge", "histogram", "summary", "untyped"}


def parse(text: str) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    """The text exposition format 0.0.4, strictly: every sample by name and labels.

    Checked: the text ends in a newline; HELP and TYPE at most once per name, TYPE before the
    name's samples and a known type; a family's samples together; names and label names of the
    allowed characters, label values escaped; values Go's floats; no series twice; counters named
    ``_total``."""
    assert text.endswith("\n")
    samples: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    types: dict[str, str] = {}
    helps: set[str] = set()
    finished: set[str] = set()
    current: str | None = None
    for line in text.splitlines():
        if line.startswith("# HELP ") or line.startswith("# TYPE "):
            _, keyword, name, *rest = line.split(" ", 3)
            assert NAME.fullmatch(name), line
            if keyword == "HELP":
                assert name not in helps, f"HELP twice: {line}"
                helps.add(name)
                assert "\n" not in (rest[0] if rest else "")
            else:
                assert name not in types and name not in samples, f"TYPE late or twice: {line}"
                assert rest and rest[0] in TYPES, line
                types[name] = rest[0]
            continue
        if line.startswith("#") or not line.strip():
            continue
        match = SAMPLE.fullmatch(line)
        assert match, f"not a sample: {line!r}"
        name = match["name"]
        if name != current:
            assert name not in finished, f"family {name} split"
            if current is not None:
                finished.add(current)
            current = name
        labels: list[tuple[str, str]] = []
        if match["labels"]:
            rest = match["labels"]
            while rest:
                label = LABEL.match(rest)
                assert label, f"bad label in {line!r}"
                labels.append((label[1], label[2]))
                rest = rest[label.end() :].removeprefix(",")
        value = match["value"]
        number = float(value) if value not in ("+Inf", "-Inf", "NaN") else float(value[-3:])
        key = tuple(sorted(labels))
        assert key not in samples.setdefault(name, {}), f"series twice: {line}"
        samples[name][key] = number
    for name, kind in types.items():
        if kind == "counter":
            assert name.endswith("_total"), name
    assert set(samples) <= set(types), "a sample without its TYPE"
    return samples


def counters(text: str) -> dict[str, int]:
    """The ``canspoofd_<count>_total`` counters by their count's name."""
    return {
        name.removeprefix("canspoofd_").removesuffix("_total"): int(series[()])
        for name, series in parse(text).items()
        if name.endswith("_total")
    }


def test_render_keeps_the_formats_rules_on_awkward_names_and_values():
    text = render(
        Reading(
            counters={
                "frames": 12,
                "nmea_consumed_GSV": 3,
                "odd-name.x": 1,
                "alert_clients_total": 2,
            },
            gauges={"gps_trusted": Gauge(True, "a \\ help\nline"), "nan": Gauge(math.nan, "x")},
            state="SUSPECT",
            info={"vehicle": 'the "demo"\\car\n2', "version": "0.1.0"},
        )
    )
    samples = parse(text)
    assert samples["canspoofd_frames_total"] == {(): 12}
    assert samples["canspoofd_nmea_consumed_GSV_total"] == {(): 3}
    assert samples["canspoofd_odd_name_x_total"] == {(): 1}
    assert samples["canspoofd_alert_clients_total"] == {(): 2}  # not _total_total
    assert samples["canspoofd_gps_trusted"] == {(): 1}
    assert math.isnan(samples["canspoofd_nan"][()])
    (info,) = samples["canspoofd_info"]
    assert dict(info)["vehicle"] == 'the \\"demo\\"\\\\car\\n2'
    states = samples["canspoofd_integrity_state"]
    assert {dict(k)["state"]: v for k, v in states.items()} == {
        s: float(s == "SUSPECT") for s in INTEGRITY_STATES
    }


def test_the_integrity_state_is_the_latest_state_event():
    tracker = StateTracker()
    assert tracker.state == "UNKNOWN"
    for event in (IntegrityState(1.0, "OK"), IntegrityState(3.0, "MITIGATED"), Started(4.0)):
        tracker.publish(event)
    assert tracker.state == "MITIGATED"


def test_the_textfile_is_replaced_whole_and_must_be_a_prom_file(tmp_path):
    previous = os.umask(0o077)  # the unit's UMask=, for this test
    try:
        _write_twice(tmp_path)
    finally:
        os.umask(previous)


def _write_twice(tmp_path):
    with pytest.raises(SourceError, match=r"reads only \*\.prom"):
        MetricsTextfile(tmp_path / "canspoofd.txt")
    path = tmp_path / "textfile" / "canspoofd.prom"
    out = MetricsTextfile(path)
    first = render(Reading(counters={"frames": 1}))
    assert out.write(first)
    with path.open() as reader:  # what node_exporter holds open while we write the next one
        assert out.write(render(Reading(counters={"frames": 2})))
        assert reader.read() == first
    assert counters(path.read_text())["frames"] == 2
    assert sorted(p.name for p in path.parent.iterdir()) == ["canspoofd.prom"]
    assert path.stat().st_mode & 0o777 == 0o644  # for node_exporter's user, whatever the umask
    assert (out.written, out.write_failed) == (2, 0)


def test_a_failed_textfile_write_is_counted_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "canspoofd.prom"
    path.mkdir()  # nothing can be renamed over a directory
    out = MetricsTextfile(path)
    assert not out.write(render(Reading(counters={})))
    assert out.write_failed == 1
    assert [p.name for p in tmp_path.iterdir()] == ["canspoofd.prom"]


def http_request(port: int, method: str, path: str) -> tuple[int, dict[str, str], bytes]:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        connection.request(method, path)
        response = connection.getresponse()
        return response.status, dict(response.getheaders()), response.read()
    finally:
        connection.close()


def test_the_http_endpoint_serves_get_metrics_and_nothing_else():
    text = render(Reading(counters={"frames": 7}))

    async def main_() -> list[tuple[int, dict[str, str], bytes]]:
        server = MetricsServer(lambda: text, port=0)
        await server.start()
        assert server.port and server._server is not None
        assert server._server.sockets[0].getsockname()[0] == "127.0.0.1"
        try:
            answers = [
                await asyncio.to_thread(http_request, server.port, method, path)
                for method, path in [
                    ("GET", "/metrics"),
                    ("HEAD", "/metrics"),
                    ("GET", "/"),
                    ("POST", "/metrics"),
                ]
            ]
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            writer.write(b"garbage\r\n\r\n")
            answers.append((int((await reader.readline()).split()[1]), {}, b""))
            writer.close()
        finally:
            await server.close()
        assert server.served == 2 and server.bad_requests == 1
        return answers

    get, head, root, post, garbage = asyncio.run(asyncio.wait_for(main_(), 30))
    assert get[0] == 200 and get[1]["Content-Type"] == CONTENT_TYPE
    assert counters(get[2].decode()) == {"frames": 7}
    assert head[0] == 200 and head[2] == b""
    assert int(head[1]["Content-Length"]) == len(text.encode())
    assert (root[0], post[0], post[1]["Allow"], garbage[0]) == (404, 405, "GET, HEAD", 400)


def test_a_port_in_use_is_one_clear_error():
    async def main_() -> None:
        first = MetricsServer(lambda: "", port=0)
        await first.start()
        try:
            with pytest.raises(SourceError, match="pass another --metrics-port"):
                await MetricsServer(lambda: "", port=first.port or 0).start()
        finally:
            await first.close()

    asyncio.run(main_())


def test_a_replays_metrics_file_holds_its_summarys_counts(tmp_path):
    can_log = tmp_path / "drive.log"
    with (FIXTURES / "attack_jump.log").open() as handle:
        can_log.write_text("".join(next(handle) for _ in range(20_000)))
    events, prom = tmp_path / "events.jsonl", tmp_path / "canspoofd.prom"
    status = main(
        [
            "replay",
            "--can",
            str(can_log),
            "--gps",
            str(FIXTURES / "attack_jump.nmea"),
            "--profile",
            str(PROFILES / "demo.toml"),
            "--quiet",
            "--events",
            str(events),
            "--metrics-file",
            str(prom),
            "--vehicle-id",
            "car-3",
        ]
    )
    assert status == 0
    summary = json.loads(events.read_text().splitlines()[-1])
    assert summary["event"] == "summary"
    text = prom.read_text()
    assert counters(text) == summary["counts"]
    samples = parse(text)
    assert dict(next(iter(samples["canspoofd_info"])))["vehicle_id"] == "car-3"
    assert samples["canspoofd_gps_trusted"][()] in (0.0, 1.0)


def test_the_daemons_metrics_answer_while_it_runs_and_match_its_summary_at_stop(tmp_path):
    profile = fast_profile()
    pty = Pty()
    iface = f"metrics-{uuid.uuid4().hex[:8]}"
    prom = tmp_path / "canspoofd.prom"
    config = DaemonConfig(
        profile=profile,
        iface=iface,
        gps=pty.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        metrics_file=prom,
        metrics_period_s=0.1,
        metrics_port=0,
        vehicle_id="car-5",
    )

    async def main_():
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        with can.Bus(interface="virtual", channel=iface) as sender:
            drive = StraightDrive(sender, profile, pty.write)
            driving = asyncio.create_task(drive.run())
            await wait_for(lambda: daemon.engine.counts["fixes"] >= 20, 15, "20 fixes")
            assert daemon.metrics_server is not None and daemon.metrics_server.port
            status, _, body = await asyncio.to_thread(
                http_request, daemon.metrics_server.port, "GET", "/metrics"
            )
            await wait_for(lambda: prom.exists(), 5, "the textfile")
            drive.jump_m = 100.0
            await wait_for(lambda: daemon.engine.counts["alerts"] >= 1, 15, "the alarm")
            await wait_for(
                lambda: parse(prom.read_text())["canspoofd_alarm_latched"][()] == 1, 5, "latched"
            )
            drive.stop = True
            await driving
        stop.set()
        return status, body.decode(), await asyncio.wait_for(run, 20)

    try:
        status, running, summary = asyncio.run(asyncio.wait_for(main_(), 60))
    finally:
        pty.close()
    assert status == 200
    while_running = parse(running)
    assert while_running["canspoofd_fixes_total"][()] >= 20
    assert while_running["canspoofd_gps_trusted"][()] == 1
    assert while_running["canspoofd_alarm_latched"][()] == 0
    at_stop = prom.read_text()
    assert counters(at_stop) == summary.counts
    assert parse(at_stop)["canspoofd_alarm_latched"][()] == 1
