"""gpsd in and out: ``--gps gpsd://HOST:PORT`` as the GPS source, and gpsd on ``--nmea-out``.

The last two tests run Debian's gpsd (3.22 here), started by the test on a free port with its
control socket in a temporary directory: one on the daemon's --nmea-out pty, read back as TPV (mode
2/3 while trusted, status 5 = dead reckoning once the GPS jumps); one on a pty fed with the
attack_jump fixture, which the daemon reads through gpsd and detects. They skip without gpsd,
unless in CI (``conftest.services_required``), where that is a failure.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from canspoofd.core.nmea import format_sentence
from canspoofd.errors import SourceError
from canspoofd.live.daemon import Daemon, DaemonConfig
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.model.backoff import Backoff
from canspoofd.sources.gpsd import (
    DEFAULT_PORT,
    GpsdSource,
    GpsdUrl,
    is_gpsd_url,
    open_gpsd_source,
    parse_gpsd_url,
    watch_command,
)
from canspoofd.sources.supervisor import SourceState
from conftest import free_port, service_binary, wait_for
from test_daemon_live import Pty, StraightDrive, fast_profile
from test_faults import (
    SteppingClock,
    demo_frame_ids,
    fixture_config,
    load_epochs,
    play_until_detected,
)
from test_nmea_out import FRAME


def require_gpsd() -> str:
    return service_binary("gpsd")


@contextlib.contextmanager
def running_gpsd(device: str | Path) -> Iterator[int]:
    """gpsd in the foreground (-N) on ``device``, opened at once (-n), read-only (-b: no probe
    strings written to our ptys), on a free port; its port. Stopped afterwards."""
    gpsd = require_gpsd()
    port = free_port()
    # A short directory: the control socket's path must fit sockaddr_un's 108 bytes.
    folder = Path(tempfile.mkdtemp(prefix="gpsd-"))
    log = (folder / "gpsd.log").open("wb")
    command = [gpsd, "-N", "-n", "-b", "-S", str(port), "-F", str(folder / "ctl"), str(device)]
    proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 10.0
        while True:
            assert proc.poll() is None, (folder / "gpsd.log").read_text()
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
                break
            assert time.monotonic() < deadline, "gpsd did not listen"
            time.sleep(0.05)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        shutil.rmtree(folder, ignore_errors=True)


def wait_until_gpsd_reads(port: int, pty: Pty) -> None:
    """gpsd drops what comes while it opens the device and syncs on the stream: write a text
    sentence until a client of its own sees it relayed, so the test's sentences all arrive."""
    probe = format_sentence("GPTXT,01,01,02,canspoofd test")
    with socket.create_connection(("127.0.0.1", port), 2.0) as client:
        client.sendall(watch_command(None))
        client.settimeout(0.05)
        received = b""
        deadline = time.monotonic() + 10.0
        while probe.encode() not in received:
            assert time.monotonic() < deadline, f"gpsd relayed nothing: {received[-500:]!r}"
            pty.write_bytes(f"{probe}\r\n".encode())
            with contextlib.suppress(TimeoutError):
                received += client.recv(65536)


class TpvWatcher:
    """A gpsd JSON client collecting TPV reports."""

    def __init__(self) -> None:
        self.tpv: list[dict] = []
        self.task: asyncio.Task[None] | None = None

    async def start(self, port: int) -> TpvWatcher:
        reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        self.writer.write(b'?WATCH={"enable":true,"json":true}\n')

        async def collect() -> None:
            while line := await reader.readline():
                report = json.loads(line)
                if report.get("class") == "TPV":
                    self.tpv.append(report)

        self.task = asyncio.create_task(collect())
        return self

    async def stop(self) -> None:
        assert self.task is not None
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.writer.close()


# -- the URL and the source against a stand-in gpsd ---------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("gpsd://", GpsdUrl("localhost", DEFAULT_PORT)),
        ("gpsd://127.0.0.1:2948", GpsdUrl("127.0.0.1", 2948)),
        ("gpsd://car.local", GpsdUrl("car.local", DEFAULT_PORT)),
        ("gpsd://[::1]:3000/dev/ttyACM0", GpsdUrl("::1", 3000, "/dev/ttyACM0")),
    ],
)
def test_urls(url, expected):
    assert is_gpsd_url(url) and parse_gpsd_url(url) == expected


@pytest.mark.parametrize("url", ["gpsd://host:99999", "gpsd://host:port", "gpsd://h:1?x=1"])
def test_bad_urls_say_how_to_write_one(url):
    with pytest.raises(SourceError, match="gpsd"):
        parse_gpsd_url(url)


def test_watch_asks_for_nmea_of_the_named_device_only():
    assert json.loads(watch_command(None)[len(b"?WATCH=") :]) == {"enable": True, "nmea": True}
    body = json.loads(watch_command("/dev/ttyACM0")[len(b"?WATCH=") :])
    assert body["device"] == "/dev/ttyACM0"


def test_no_gpsd_listening_is_a_one_line_error_naming_the_fix():
    with pytest.raises(SourceError, match=r"cannot reach gpsd at 127\.0\.0\.1.*start it"):
        open_gpsd_source(f"gpsd://127.0.0.1:{free_port()}", lambda line, t: None)


def test_lines_json_and_noise_then_a_restart_of_gpsd_is_a_reconnect():
    """A stand-in gpsd (a TCP server) sends its banner, sentences split across writes, a line of
    noise and an ERROR, then closes; the source reconnects and the next sentences flow."""
    got: list[tuple[str, float]] = []
    watches: list[bytes] = []
    rmc = "$GPRMC,000000.00,A,4217.99875,N,08313.79911,W,0.22,166.5,010126,,,A*78"

    async def main() -> GpsdSource:
        connections = 0

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal connections
            connections += 1
            watches.append(await reader.readline())
            writer.write(b'{"class":"VERSION","release":"3.22"}\r\n')
            if connections == 1:
                writer.write(rmc[:30].encode())
                await writer.drain()
                await asyncio.sleep(0.05)
                writer.write(rmc[30:].encode() + b"\r\nnot a sentence\r\n")
                writer.write(b'{"class":"ERROR","message":"unrecognized device"}\r\n')
                await writer.drain()
                writer.close()
                return
            writer.write(rmc.encode() + b"\r\n")
            await writer.drain()
            await asyncio.sleep(5)

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        stamps = iter(range(100, 200))
        source = open_gpsd_source(
            f"gpsd://127.0.0.1:{port}/dev/ttyX",
            lambda line, t: got.append((line, t)),
            backoff=Backoff(initial_s=0.01, max_s=0.05),
            stamp=lambda: float(next(stamps)),
        )
        task = asyncio.create_task(source.run())
        try:
            await wait_for(lambda: len(got) == 2, 5, "the sentence again after the reconnect")
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await source.close()
            server.close()
        return source

    source = asyncio.run(asyncio.wait_for(main(), 20))
    assert [line for line, _ in got] == [rmc, rmc]
    assert got[0][1] < got[1][1]  # each stamped when it was read
    assert all(b'"device":"/dev/ttyX"' in w and b'"nmea":true' in w for w in watches)
    assert (source.failures, source.reconnects, source.lines) == (1, 1, 2)
    assert (source.gpsd_messages, source.gpsd_errors) == (3, 1)
    assert source.noise_lines == 1 and source.noise_bytes == len("not a sentence\r\n")
    assert source.state is SourceState.CLOSED


# -- a real gpsd ----------------------------------------------------------------------------------


def test_gpsd_on_nmea_out_reports_dead_reckoning_while_gps_is_distrusted(tmp_path):
    """The demo car drives north; gpsd reads --nmea-out. Trusted: TPV of mode 2/3 from the
    receiver's own sentences, no DR status. After a 100 m jump east: TPV status 5 (DR), each
    of mode 2 or 3, on the true track, and never a jumped position."""
    require_gpsd()
    profile = fast_profile()
    channel = f"gpsd-out-{uuid.uuid4().hex[:8]}"
    gps = Pty()
    out_path = tmp_path / "nmea"
    config = DaemonConfig(
        profile=profile,
        iface=channel,
        gps=gps.name,
        can_interface="virtual",
        alert_socket=None,
        log_events=False,
        consecutive=1,
        nmea_out=out_path,
    )

    async def main() -> list[dict]:
        daemon = Daemon(config, SdNotifier(None))
        stop = asyncio.Event()
        run = asyncio.create_task(daemon.serve(stop))
        await wait_for(
            lambda: run.done() or (daemon.nmea_out is not None and daemon.nmea_out.kind == "pty"),
            10,
            "the NMEA output",
        )
        assert not run.done(), run
        sender = can.Bus(channel=channel, interface="virtual")
        car = StraightDrive(sender, profile, gps.write)
        driver = asyncio.create_task(car.run())
        watcher: TpvWatcher | None = None
        try:
            with running_gpsd(out_path) as port:
                watcher = await TpvWatcher().start(port)

                def fixes(dr: bool) -> list[dict]:
                    return [
                        t
                        for t in watcher.tpv
                        if t.get("mode", 0) >= 2 and (t.get("status") == 5) == dr
                    ]

                await wait_for(lambda: daemon.engine.counts["fixes_tested"] >= 5, 10, "tests")
                await wait_for(lambda: len(fixes(False)) >= 3, 10, "TPV of the receiver's fixes")
                car.jump_m = 100.0
                await wait_for(lambda: daemon.engine.counts["spoofing_detected"] == 1, 5, "alarm")
                await wait_for(lambda: len(fixes(True)) >= 2, 10, "TPV with status 5 (DR)")
                await watcher.stop()
        finally:
            car.stop = True
            await driver
            stop.set()
            await asyncio.wait_for(run, 10)
            sender.shutdown()
        assert watcher is not None
        return watcher.tpv

    try:
        tpv = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        gps.close()
    trusted = [t for t in tpv if t.get("mode", 0) >= 2 and t.get("status") != 5]
    dr = [t for t in tpv if t.get("status") == 5]
    # Mode 2 from an epoch's RMC alone, 3 once its GGA is in.
    assert all(t["mode"] in (2, 3) for t in trusted) and any(t["mode"] == 3 for t in trusted)
    # Once distrusted, gpsd reports only dead reckoning, and every report is a fix.
    assert all(t.get("status") == 5 and t["mode"] in (2, 3) for t in tpv[tpv.index(dr[0]) :])
    for report in tpv:
        if "lat" in report:
            east_m, _ = FRAME.to_xy(report["lat"], report["lon"])
            assert abs(east_m) < 10.0, f"a position off the true track reached gpsd: {report}"


def play_through_gpsd(tmp_path, query: str = "", gps_taken=None):
    """attack_jump's first 62 s: its NMEA on a pty that a real gpsd reads, its CAN the fixture's
    frames, the daemon's GPS gpsd://127.0.0.1:PORT{query}; until the jump is detected."""
    require_gpsd()
    pty = Pty()
    epochs = load_epochs("attack_jump", demo_frame_ids(), until_s=62.0)
    clock = SteppingClock(epochs[0].time_s)
    with running_gpsd(pty.name) as port:
        wait_until_gpsd_reads(port, pty)
        config = fixture_config(tmp_path, clock, gps=f"gpsd://127.0.0.1:{port}{query}")
        summary = play_until_detected(config, clock, pty, epochs, config.iface, gps_taken=gps_taken)
    return epochs, summary.counts


@pytest.mark.slow
def test_daemon_reads_a_fixture_through_gpsd_and_detects_its_jump(tmp_path):
    """Every sentence arrives through gpsd and the jump is caught."""
    epochs, counts = play_through_gpsd(tmp_path)
    sentences = sum(len(e.lines) for e in epochs)
    assert counts["spoofing_detected"] == 1
    assert counts["nmea_sentences"] == sentences and counts["bad_inputs"] == 0, counts
    assert counts["gps_lines"] == sentences and counts["gpsd_messages"] >= 3, counts
    assert counts["gps_failures"] == 0


@pytest.mark.slow
def test_daemon_watching_tpv_reads_the_fixture_and_detects_its_jump(tmp_path):
    """The same drive through gpsd's JSON TPV reports (?watch=tpv): every report is a fix or
    gpsd's own no-fix, none is bad input, and the jump is caught."""
    # An epoch (RMC + GGA) is at least one TPV; gpsd may report it a line or two late.
    epochs, counts = play_through_gpsd(
        tmp_path,
        "?watch=tpv",
        gps_taken=lambda daemon: 2 * (daemon.engine.counts["gpsd_reports"] + 2),
    )
    assert counts["spoofing_detected"] == 1 and counts["bad_inputs"] == 0, counts
    assert counts["gpsd_tpv_reports"] == counts["gpsd_reports"] >= len(epochs) - 2, counts
    assert counts["fixes"] >= len(epochs) // 2 and counts.get("nmea_sentences", 0) == 0, counts
    assert counts["fixes"] <= len(epochs), counts  # one fix an epoch, however often reported
    assert counts["gps_failures"] == 0
