"""The alert socket's fan-out: many clients, a stuck client drops only its own events."""

from __future__ import annotations

import asyncio
import json
import os
import resource
import socket
import stat

import pytest

from canspoofd.errors import SourceError
from canspoofd.model.events import GpsLost, Position
from canspoofd.sinks.alert_socket import AlertSocketServer, descriptor_budget
from conftest import wait_for


def test_fan_out_and_slow_client(tmp_path):
    path = tmp_path / "run" / "alerts.sock"  # the parent is created

    async def main() -> None:
        server = AlertSocketServer(path, queue_size=16)
        await server.start()
        try:
            fast_r, fast_w = await asyncio.open_unix_connection(str(path))
            # A client that never reads, with a tiny receive buffer so it backs up at once.
            stuck = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
            stuck.connect(str(path))
            await wait_for(lambda: server.clients == 2)
            total = 3000
            got: list[dict[str, object]] = []

            async def read_fast() -> None:
                while len(got) < total:
                    got.append(json.loads(await fast_r.readline()))

            reader = asyncio.create_task(read_fast())
            for n in range(total):
                server.publish(Position(time=float(n), lat=1.0, lon=2.0, source="gps" + "x" * 200))
                if n % 16 == 15:
                    await asyncio.sleep(
                        0
                    )  # let the fast client's writer run, as the real loop does
            await asyncio.wait_for(reader, 10)
            assert [e["time"] for e in got] == [float(n) for n in range(total)]
            assert server.dropped > 0  # only the stuck client lost events
            # Hang-ups are noticed and forgotten.
            stuck.close()
            fast_w.close()
            await wait_for(lambda: server.clients == 0)
            server.publish(GpsLost(time=1.0, last_fix_time=0.0))  # nobody to send to: no error
        finally:
            await server.close()
        assert not path.exists()

    asyncio.run(asyncio.wait_for(main(), 30))


def test_stale_socket_is_replaced_and_live_one_refused(tmp_path):
    path = tmp_path / "alerts.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays behind, nobody listens: stale

    async def main() -> None:
        first = AlertSocketServer(path)
        await first.start()
        try:
            second = AlertSocketServer(path)
            with pytest.raises(SourceError, match="in use"):
                await second.start()
        finally:
            await first.close()

    asyncio.run(main())


def test_not_a_socket_is_refused(tmp_path):
    path = tmp_path / "alerts.sock"
    path.write_text("x")

    async def main() -> None:
        with pytest.raises(SourceError, match="not a socket"):
            await AlertSocketServer(path).start()

    asyncio.run(main())


def test_clients_over_the_cap_are_refused_and_counted(tmp_path):
    path = tmp_path / "run" / "alerts.sock"

    async def main() -> None:
        server = AlertSocketServer(path, max_clients=2)
        await server.start()
        try:
            served = [await asyncio.open_unix_connection(str(path)) for _ in range(2)]
            await wait_for(lambda: server.clients == 2)
            refused = [await asyncio.open_unix_connection(str(path)) for _ in range(3)]
            for reader, _ in refused:  # closed at once: end of file, nothing sent
                assert await asyncio.wait_for(reader.read(), 5) == b""
            assert server.refused == 3 and server.clients == 2
            # A served client that leaves makes room for the next one.
            served[0][1].close()
            await wait_for(lambda: server.clients == 1)
            reader, writer = await asyncio.open_unix_connection(str(path))
            await wait_for(lambda: server.clients == 2)
            server.publish(GpsLost(time=1.0, last_fix_time=0.0))
            assert json.loads(await asyncio.wait_for(reader.readline(), 5))["event"] == "gps_lost"
            assert server.refused == 3
            for _, w in (*served, *refused, (reader, writer)):
                w.close()
        finally:
            await server.close()

    asyncio.run(asyncio.wait_for(main(), 20))
    # GPS positions are personal data: the directory we create is not world-readable.
    assert stat.S_IMODE(os.stat(path.parent).st_mode) & 0o007 == 0


def test_descriptor_budget_leaves_the_reserve():
    budget = descriptor_budget(reserve=16)
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    assert budget.open_now >= 3  # stdin, stdout, stderr at least
    if soft != resource.RLIM_INFINITY:
        assert budget.room == max(0, soft - budget.open_now - 16)
