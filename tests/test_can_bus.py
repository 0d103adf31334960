"""The CAN supervisor: backoff, re-creating the bus after a failure, both reader paths.

SocketCAN is not available on every test machine, so the socketcan path (a
bus with a file descriptor, watched with add_reader) is exercised with a fake
bus over a socketpair that fails the way socketcan does (CanOperationError
with ENETDOWN / ENODEV), and the thread path with python-can's virtual bus.
"""

from __future__ import annotations

import asyncio
import errno
import itertools
import socket
import subprocess
import sys

import can
import pytest
from structlog.testing import capture_logs

from canspoofd.errors import SourceError
from canspoofd.model.backoff import Backoff
from canspoofd.sources import can_bus
from canspoofd.sources.can_bus import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_RESTARTED,
    BusState,
    CanSource,
    bus_state_of,
    make_bus_factory,
    missing_interface_hint,
    open_can_source,
)
from conftest import PROFILES, wait_for

_channels = itertools.count()


class FdBus(can.BusABC):
    """A socketcan look-alike: readable fd, recv(0) raises CanOperationError(errno) on command."""

    def __init__(self, **kwargs) -> None:
        self._ours, self.peer = socket.socketpair()
        self._ours.setblocking(False)
        super().__init__(channel="fake0", **kwargs)

    def fileno(self) -> int:
        return self._ours.fileno()

    def _recv_internal(self, timeout):
        try:
            byte = self._ours.recv(1)
        except BlockingIOError:
            return None, True
        if byte == b"D":
            raise can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
        return can.Message(arbitration_id=byte[0], data=b"\x01", timestamp=123.0), True

    def send(self, msg, timeout=None) -> None:
        raise NotImplementedError

    def shutdown(self) -> None:
        super().shutdown()
        self._ours.close()
        self.peer.close()


def test_backoff_doubles_to_the_cap():
    assert [Backoff().delay_s(n) for n in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]


def test_virtual_bus_is_recreated_after_failures_with_backoff():
    channel = f"test-can-{next(_channels)}"
    plan: list[BaseException | None] = [None]  # first open succeeds
    made: list[can.BusABC] = []

    def factory() -> can.BusABC:
        outcome = plan.pop(0) if plan else None
        if outcome is not None:
            raise outcome
        bus = can.Bus(channel=channel, interface="virtual")
        made.append(bus)
        return bus

    delays: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        delays.append(seconds)
        await asyncio.sleep(0)

    async def main() -> None:
        got: list[can.Message] = []
        with capture_logs() as logs:
            source = CanSource(
                factory, got.append, name=channel, sleep=fake_sleep, thread_poll_s=0.02
            )
            source.open()
            task = asyncio.create_task(source.run())
            sender = can.Bus(channel=channel, interface="virtual")
            try:
                sender.send(can.Message(arbitration_id=0x10, data=b"\x01"))
                await wait_for(lambda: len(got) == 1)
                # The interface "disappears": the bus fails, and re-creating it fails twice.
                plan.extend(
                    [
                        OSError(errno.ENODEV, "No such device"),
                        OSError(errno.ENODEV, "No such device"),
                    ]
                )
                made[0].shutdown()
                await wait_for(lambda: source.reconnects == 1)
                assert delays == [0.5, 1.0, 2.0]
                assert len(made) == 2 and source.state == "up"
                # No frame on the new bus yet: failing again continues the backoff.
                made[1].shutdown()
                await wait_for(lambda: source.reconnects == 2)
                assert delays[3:] == [4.0]
                # Frames flow on the re-created bus; the first one resets the backoff.
                sender.send(can.Message(arbitration_id=0x11, data=b"\x02"))
                await wait_for(lambda: len(got) == 2)
                assert got[1].arbitration_id == 0x11
                made[2].shutdown()
                await wait_for(lambda: source.reconnects == 3)
                assert delays[4:] == [0.5]
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
                await source.close()
                sender.shutdown()
        kinds = [entry["event"] for entry in logs]
        assert kinds[:4] == ["can_down", "can_reopen_failed", "can_reopen_failed", "can_up"]
        failed = [e for e in logs if e["event"] == "can_reopen_failed"]
        assert failed[0]["errno"] == errno.ENODEV and failed[0]["next_retry_s"] == 1.0
        assert source.failures == 3 and source.state == "closed"

    asyncio.run(asyncio.wait_for(main(), 20))


def test_fd_bus_reader_survives_enetdown():
    made: list[FdBus] = []

    def factory() -> FdBus:
        made.append(FdBus())
        return made[-1]

    async def no_sleep(seconds: float) -> None:
        await asyncio.sleep(0)

    async def main() -> None:
        got: list[can.Message] = []
        with capture_logs() as logs:
            source = CanSource(factory, got.append, name="fake0", sleep=no_sleep)
            source.open()
            task = asyncio.create_task(source.run())
            try:
                made[0].peer.send(b"\x20\x21")
                await wait_for(lambda: len(got) == 2)
                assert got[0].timestamp == 123.0  # the frame's own stamp is kept
                made[0].peer.send(b"D")
                await wait_for(lambda: source.reconnects == 1)
                made[1].peer.send(b"\x22")
                await wait_for(lambda: len(got) == 3)
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
                await source.close()
        down = next(e for e in logs if e["event"] == "can_down")
        assert down["errno"] == errno.ENETDOWN

    asyncio.run(asyncio.wait_for(main(), 10))


def test_a_drained_socket_is_held_and_catch_up_reads_its_queue(monkeypatch):
    monkeypatch.setattr(can_bus, "HOLD_MIN_S", 1.0)  # the hold as a busy bus has grown it
    bus = FdBus()

    async def main() -> None:
        got: list[int] = []
        source = CanSource(
            lambda: bus, lambda m: got.append(m.arbitration_id), name="fake0", hold_s=30.0
        )
        source.open()
        task = asyncio.create_task(source.run())
        try:
            bus.peer.send(b"\x20")  # a quiet socket is watched: the first frame wakes the loop
            await wait_for(lambda: got == [0x20])
            bus.peer.send(b"\x21\x22")
            await asyncio.sleep(0.3)
            assert got == [0x20]  # held: the frames wait in the socket
            source.catch_up()  # what the daemon does before a GPS input
            assert got == [0x20, 0x21, 0x22]
            # Held again, for HOLD_FRAMES at the rate just seen (2 frames in 0.3 s: ~2.4 s), not
            # the 30 s at most: a busier bus is read sooner.
            bus.peer.send(b"\x23")
            await wait_for(lambda: got[-1] == 0x23, timeout_s=10)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_a_bus_that_wakes_up_is_held_briefly_until_its_rate_is_seen():
    bus = FdBus()

    async def main() -> None:
        got: list[int] = []
        source = CanSource(
            lambda: bus, lambda m: got.append(m.arbitration_id), name="fake0", hold_s=30.0
        )
        source.open()
        task = asyncio.create_task(source.run())
        try:
            bus.peer.send(b"\x20")
            await wait_for(lambda: got == [0x20])
            bus.peer.send(b"\x21\x22")  # held HOLD_MIN_S, twice that at most: not 30 s
            await wait_for(lambda: len(got) == 3, timeout_s=1)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()

    asyncio.run(asyncio.wait_for(main(), 10))


class FilteringFdBus(FdBus):
    """Filters in python-can, not the kernel: recv(0) gives up at the first frame they drop."""

    def _recv_internal(self, timeout):
        msg, _ = super()._recv_internal(timeout)
        return msg, False


def test_frames_filtered_in_python_can_do_not_end_a_drain():
    bus = FilteringFdBus(can_filters=[{"can_id": 0x20, "can_mask": 0x7FF}])

    async def main() -> None:
        got: list[int] = []
        source = CanSource(
            lambda: bus, lambda m: got.append(m.arbitration_id), name="fake0", hold_s=30.0
        )
        source.open()
        task = asyncio.create_task(source.run())
        try:
            # The first frame passes, so the drain holds the socket after it: the frames behind
            # the dropped ones would wait the whole 30 s if a drain ended at the first drop.
            bus.peer.send(b"\x20\x30\x30\x20")
            await wait_for(lambda: len(got) == 2, timeout_s=5)
            assert got == [0x20, 0x20]
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_a_handler_error_is_not_a_bus_failure():
    channel = f"test-can-{next(_channels)}"
    calls: list[int] = []

    def handler(msg: can.Message) -> None:
        calls.append(msg.arbitration_id)
        raise ZeroDivisionError("bug")

    async def main() -> None:
        source = CanSource(
            lambda: can.Bus(channel=channel, interface="virtual"),
            handler,
            name=channel,
            thread_poll_s=0.02,
        )
        source.open()
        task = asyncio.create_task(source.run())
        sender = can.Bus(channel=channel, interface="virtual")
        try:
            for n in range(3):
                sender.send(can.Message(arbitration_id=n, data=b""))
            await wait_for(lambda: len(calls) == 3)
            assert source.failures == 0 and source.frames == 3
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()
            sender.shutdown()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_socketcan_factory_waits_for_the_link_to_exist_and_be_up(tmp_path, monkeypatch):
    monkeypatch.setattr(can_bus, "SYS_NET", tmp_path)
    factory = make_bus_factory("vcan9", "socketcan", None)
    with pytest.raises(OSError) as gone:
        factory()
    assert gone.value.errno == errno.ENODEV
    (tmp_path / "vcan9").mkdir()
    (tmp_path / "vcan9" / "flags").write_text("0x80\n")  # exists, IFF_UP clear
    with pytest.raises(OSError) as down:
        factory()
    assert down.value.errno == errno.ENETDOWN


@pytest.mark.parametrize("iface", ["vcan0", "vcan7"])
def test_a_missing_vcan_is_created_with_its_module_loaded(iface):
    hint = missing_interface_hint(iface)
    assert hint.startswith(f"CAN interface {iface} does not exist")
    modprobe = hint.index("sudo modprobe vcan &&")
    assert modprobe < hint.index(f"sudo ip link add dev {iface} type vcan &&")
    assert hint.endswith(f"sudo ip link set up {iface}")
    assert "--iface" not in hint


@pytest.mark.parametrize("iface", ["can0", "slcan0", "nosuchcan0"])
def test_a_missing_adapter_is_never_faked_with_a_vcan(iface):
    hint = missing_interface_hint(iface)
    assert "type vcan" not in hint and "modprobe vcan" not in hint
    assert "ip link add" not in hint
    assert "adapter is not present" in hint and "ip link show" in hint
    assert f"ip link set {iface} up type can bitrate 500000" in hint
    assert "systemd-networkd .network" in hint
    assert "--iface" not in hint


def test_absent_socketcan_interface_is_one_line_source_error():
    with pytest.raises(SourceError) as err:
        open_can_source("nosuchcan0", "socketcan", lambda m: None, filters=None)
    text = str(err.value)
    assert text == missing_interface_hint("nosuchcan0")
    assert "\n" not in text


@pytest.mark.skipif(
    not can_bus.SYS_NET.is_dir(), reason="no /sys/class/net to tell a link is absent"
)
def test_the_daemon_names_the_missing_adapter_and_exits_2(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "canspoofd",
            "--iface",
            "nosuch0",
            "--gps",
            "X",
            "--profile",
            str(PROFILES / "demo.toml"),
            "--alert-socket",
            "none",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip() == f"canspoofd: error: {missing_interface_hint('nosuch0')}"


def test_unknown_interface_type_is_source_error():
    with pytest.raises(SourceError, match="--can-interface"):
        open_can_source("x", "no-such-python-can-interface", lambda m: None, filters=None)


def test_link_coming_back_up_cuts_the_backoff_short():
    """A 10 s backoff, but the (socketcan) link probe sees the link up after ~0.5 s: re-open."""
    channel = f"test-can-{next(_channels)}"
    link = {"up": True}
    made: list[can.BusABC] = []

    def factory() -> can.BusABC:
        if not link["up"]:
            raise OSError(errno.ENETDOWN, "Network is down")
        made.append(can.Bus(channel=channel, interface="virtual"))
        return made[-1]

    def probe() -> bool:
        return link["up"]

    slept: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        slept.append(seconds)
        if len(slept) == 2:
            link["up"] = True  # the link returns during the wait
        await asyncio.sleep(0)

    async def main() -> None:
        source = CanSource(
            factory,
            lambda m: None,
            name=channel,
            backoff=Backoff(10.0, 10.0),
            sleep=fake_sleep,
            thread_poll_s=0.02,
            link_probe=probe,
        )
        source.open()
        task = asyncio.create_task(source.run())
        try:
            link["up"] = False
            made[0].shutdown()
            await wait_for(lambda: source.reconnects == 1)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()
        assert sum(slept) == pytest.approx(0.5)  # two probe periods, not the 10 s backoff

    asyncio.run(asyncio.wait_for(main(), 10))


def _error_frame(error_class: int, controller: int = 0) -> can.Message:
    """An error frame as python-can's socketcan gives it: the class in the ID, detail in data."""
    return can.Message(
        is_error_frame=True,
        arbitration_id=error_class,
        is_extended_id=False,
        data=bytes([0, controller, 0, 0, 0, 0, 0, 0]),
    )


def test_the_bus_state_follows_error_frames_and_frames_keep_flowing():
    """Warning, error-passive, bus-off and a restart: each change logged once, all frames kept."""
    channel = f"test-can-{next(_channels)}"
    sent = [
        can.Message(arbitration_id=0x10, data=b"\x01"),
        _error_frame(CAN_ERR_CRTL, 0x08),  # TX warning
        _error_frame(CAN_ERR_CRTL, 0x20),  # TX passive
        _error_frame(CAN_ERR_CRTL, 0x20),  # said again: no new change
        can.Message(arbitration_id=0x11, data=b"\x02"),
        _error_frame(CAN_ERR_BUSOFF),
        _error_frame(0x08),  # a protocol error: no state in it
        _error_frame(CAN_ERR_RESTARTED),
        can.Message(arbitration_id=0x12, data=b"\x03"),
    ]
    got: list[can.Message] = []
    states: list[BusState] = []

    def handler(msg: can.Message) -> None:
        got.append(msg)
        states.append(source.bus_state)

    source = CanSource(
        lambda: can.Bus(channel=channel, interface="virtual"),
        handler,
        name=channel,
        thread_poll_s=0.02,
    )

    async def main() -> None:
        with capture_logs() as logs:
            source.open()
            task = asyncio.create_task(source.run())
            sender = can.Bus(channel=channel, interface="virtual")
            try:
                for msg in sent:
                    sender.send(msg)
                await wait_for(lambda: len(got) == len(sent))
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
                await source.close()
                sender.shutdown()
        changes = [
            (e["old"], e["new"], e["cause"], e["log_level"])
            for e in logs
            if e["event"] == "can_bus_state"
        ]
        assert changes == [
            ("error-active", "warning", "controller", "warning"),
            ("warning", "error-passive", "controller", "warning"),
            ("error-passive", "bus-off", "busoff", "warning"),
            ("bus-off", "error-active", "restarted", "info"),
        ]

    asyncio.run(asyncio.wait_for(main(), 10))
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in sent]
    A, W, P, B = BusState.ERROR_ACTIVE, BusState.WARNING, BusState.ERROR_PASSIVE, BusState.BUS_OFF
    assert states == [A, W, P, P, P, B, B, A, A]  # the state as the handler saw each frame
    assert source.bus_state is A and source.error_frames == 6 and source.frames == 9
    assert source.bus_state_changes == {W: 1, P: 1, B: 1, A: 1}


@pytest.mark.parametrize(
    "error_class,controller,state",
    [
        (CAN_ERR_CRTL, 0x04, BusState.WARNING),  # RX warning
        (CAN_ERR_CRTL, 0x10, BusState.ERROR_PASSIVE),  # RX passive
        (CAN_ERR_CRTL, 0x14, BusState.ERROR_PASSIVE),  # passive outranks warning
        (CAN_ERR_CRTL, 0x40, BusState.ERROR_ACTIVE),  # back to active
        (CAN_ERR_CRTL, 0x01, None),  # RX overflow: no state
        (CAN_ERR_CRTL | CAN_ERR_BUSOFF, 0x20, BusState.BUS_OFF),
        (0x20, 0x00, None),  # no ACK
    ],
)
def test_error_frames_classify_into_bus_states(error_class, controller, state):
    reported = bus_state_of(_error_frame(error_class, controller))
    assert (reported[0] if reported else None) is state


def test_a_short_controller_error_frame_reports_no_state():
    assert (
        bus_state_of(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_CRTL, data=b"\0"))
        is None
    )
    assert (
        bus_state_of(can.Message(arbitration_id=CAN_ERR_BUSOFF, data=b"")) is None
    )  # not an error frame


def test_a_reopened_bus_starts_error_active():
    channel = f"test-can-{next(_channels)}"
    made: list[can.BusABC] = []

    def factory() -> can.BusABC:
        made.append(can.Bus(channel=channel, interface="virtual"))
        return made[-1]

    async def no_sleep(seconds: float) -> None:
        await asyncio.sleep(0)

    async def main() -> CanSource:
        source = CanSource(
            factory, lambda m: None, name=channel, sleep=no_sleep, thread_poll_s=0.02
        )
        source.open()
        task = asyncio.create_task(source.run())
        sender = can.Bus(channel=channel, interface="virtual")
        try:
            sender.send(_error_frame(CAN_ERR_BUSOFF))
            await wait_for(lambda: source.bus_state is BusState.BUS_OFF)
            made[0].shutdown()  # the admin takes the link down and up again
            await wait_for(lambda: source.reconnects == 1)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await source.close()
            sender.shutdown()
        return source

    source = asyncio.run(asyncio.wait_for(main(), 10))
    assert source.bus_state is BusState.ERROR_ACTIVE
    assert source.bus_state_changes == {BusState.BUS_OFF: 1, BusState.ERROR_ACTIVE: 1}
