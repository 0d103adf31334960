"""Live CAN input: a python-can bus, supervised so that a link going away never stops the daemon.

The supervisor owns one bus at a time. Frames are read without blocking the
event loop: when the bus has a file descriptor (socketcan) the loop watches it
with ``add_reader`` and drains it with ``recv(0)``; otherwise (``virtual`` and
other thread-only interfaces) a small reader thread hands each frame to the
loop with ``call_soon_threadsafe``. We do this ourselves rather than through
``can.Notifier`` because the Notifier's ``add_reader`` path calls ``recv`` in a
bare loop callback: an ENETDOWN there goes to the loop's exception handler,
never to a listener, and nothing would reconnect.

With ``hold_s`` (READ_HOLD_S; off by default, see below) the descriptor is
left unwatched for a moment after a drain and the frames queue in the socket:
a car's speed and steering frames would otherwise wake the loop 150 times a
second, and the wake-up, not the frame, was most of the daemon's CPU. The
kernel stamped each frame on arrival, so a held frame keeps its time, and
``catch_up()`` reads the queue at once: the daemon calls it before each GPS
input, which is then tested against every frame that came before it. It is
off by default until its effect in the vcan tier's slow VM is measured (see
development.md's live cost).

Any exception from ``recv`` (OSError, can.CanOperationError: ENETDOWN when the
link is set down, ENODEV when it is deleted) marks the bus failed. The
reconnect supervisor (supervisor.py) then closes it and re-creates it through
the bus factory with exponential backoff (0.5 s doubling to 10 s), which starts
again from 0.5 s only once a frame arrives. On socketcan a re-created socket is
accepted only once the interface exists *and* is up, because the kernel lets a
raw socket bind to a down interface and then fails it at once with ENETDOWN,
which would otherwise flap up/down every 0.5 s. While waiting, a socketcan link
is watched in sysfs every 0.25 s (a file read: cheap, and allowed where netlink
is not), and the moment it goes from down or absent to up the re-open is tried
at once.

Error frames (SocketCAN delivers them once the socket's error filter asks, as
python-can's does) say how the controller itself is doing: its
fault-confinement state (ISO 11898-1: error-active, warning, error-passive,
bus-off) is kept as ``bus_state`` and each change logged once
(``can_bus_state``). The state only informs; frames keep flowing either way.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import select
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from enum import StrEnum
from pathlib import Path
from typing import Any, NoReturn

import can

from canspoofd.errors import SourceError
from canspoofd.log import get_logger
from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff
from canspoofd.sources.supervisor import (
    LinkProbe,
    Sleep,
    SourceState,
    Supervisor,
    errno_of,
)

FrameHandler = Callable[[can.Message], None]
BusFactory = Callable[[], can.BusABC]

SYS_NET = Path("/sys/class/net")
IFF_UP = 0x1
# Frames handed over per readiness callback before yielding to the loop, so a
# flooded bus cannot starve the GPS reader, the socket clients or the watchdog.
DRAIN_BATCH = 256
# How long the descriptor stays unwatched after a drain: at most READ_HOLD_S, no longer than
# HOLD_FRAMES take to arrive at the rate the last drain saw, and at most twice the hold before (from
# HOLD_MIN_S after QUIET_S without a frame, so a bus that wakes up full is not held long while its
# rate is unknown). A socket's default receive buffer (212 KB) holds about 200 SocketCAN skbs and 90
# UDP datagrams (python-can's udp_multicast), so 16 stay far from either: a car's kernel-filtered
# speed and steering (150 frames/s) are held the whole 50 ms, a full 500 kbit/s bus that no kernel
# filter thins (4,000 frames/s) 4 ms. bench/live_cost.py: 150 frames/s and 5 fixes took 4.6-5.7 %
# of a core read at every frame, 2.8-2.9 % held.
READ_HOLD_S = 0.05
HOLD_FRAMES = 16
HOLD_MIN_S = 0.002
QUIET_S = 1.0

# linux/can/error.h: the error class is in the error frame's ID, the controller's detail in data[1].
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


class BusState(StrEnum):
    """The controller's fault-confinement state (ISO 11898-1), as SocketCAN's error frames say.

    Warning: an error counter reached 96; error-passive: 128 (the node may no longer signal
    errors actively); bus-off: the transmit counter passed 255 and the node left the bus until
    it is restarted (``ip link set ... type can restart-ms``).
    """

    ERROR_ACTIVE = "error-active"
    WARNING = "warning"
    ERROR_PASSIVE = "error-passive"
    BUS_OFF = "bus-off"


def bus_state_of(msg: can.Message) -> tuple[BusState, str] | None:
    """The state an error frame reports and why (the error class), or None if it reports none.

    Protocol, ACK or overflow errors say nothing about the state; bus-off outranks a restart
    and passive outranks warning when one frame carries both.
    """
    if not msg.is_error_frame:
        return None
    cls = msg.arbitration_id
    if cls & CAN_ERR_BUSOFF:
        return BusState.BUS_OFF, "busoff"
    if cls & CAN_ERR_RESTARTED:
        return BusState.ERROR_ACTIVE, "restarted"
    if not cls & CAN_ERR_CRTL or len(msg.data) < 2:
        return None
    detail = msg.data[1]
    if detail & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        return BusState.ERROR_PASSIVE, "controller"
    if detail & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
        return BusState.WARNING, "controller"
    if detail & CAN_ERR_CRTL_ACTIVE:
        return BusState.ERROR_ACTIVE, "controller"
    return None


def make_bus_factory(
    iface: str, interface: str, filters: list[dict[str, Any]] | None
) -> BusFactory:
    """A factory for the configured bus; on socketcan it refuses a missing or down link."""

    def factory() -> can.BusABC:
        if interface == "socketcan":
            _require_link_up(iface)
        return can.Bus(channel=iface, interface=interface, can_filters=filters)

    return factory


def _require_link_up(iface: str) -> None:
    if not SYS_NET.is_dir():
        return  # no sysfs (unusual container): let the bind itself decide
    flags_path = SYS_NET / iface / "flags"
    try:
        flags = int(flags_path.read_text().strip(), 16)
    except FileNotFoundError:
        raise OSError(errno.ENODEV, f"no such device {iface}") from None
    except (OSError, ValueError):
        return
    if not flags & IFF_UP:
        raise OSError(errno.ENETDOWN, f"{iface} is down")


def link_is_up(iface: str) -> bool:
    try:
        _require_link_up(iface)
    except OSError:
        return False
    return True


def link_exists(iface: str) -> bool | None:
    """Whether a network interface exists (None: cannot tell)."""
    if not SYS_NET.is_dir():
        return None
    return (SYS_NET / iface).exists()


def missing_interface_hint(iface: str) -> str:
    """What to do about a SocketCAN interface that does not exist, by the kind its name says.

    A ``vcan*`` name is a virtual bus to create (the vcan module is not loaded on a fresh
    system, so ``ip link add ... type vcan`` alone fails). Any other name is a real adapter
    that is absent or not configured: a vcan of that name would be a silent bus that looks
    like the car's.
    """
    if iface.startswith("vcan"):
        return (
            f"CAN interface {iface} does not exist: create the virtual bus with "
            f"sudo modprobe vcan && sudo ip link add dev {iface} type vcan && "
            f"sudo ip link set up {iface}"
        )
    return (
        f"CAN interface {iface} does not exist: the adapter is not present; check that the "
        "USB CAN adapter is plugged in and its driver loaded (ip link show lists the "
        f"interfaces there are), then bring {iface} up at the car's bitrate "
        f"(sudo ip link set {iface} up type can bitrate 500000) or with a systemd-networkd "
        f".network file for {iface}"
    )


def open_error(iface: str, interface: str, exc: BaseException) -> SourceError:
    """A start-up failure to open the bus, as one line that says what to do."""
    code = errno_of(exc)
    if isinstance(exc, can.CanInterfaceNotImplementedError):
        return SourceError(
            f"CAN interface type {interface!r} is not available ({exc}): "
            "pass --can-interface socketcan (or another python-can interface)"
        )
    if interface == "socketcan":
        if code == errno.ENODEV:
            return SourceError(missing_interface_hint(iface))
        if code in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return SourceError(
                "this kernel has no SocketCAN: modprobe can can_raw (and vcan for a "
                "virtual bus), or pass --can-interface"
            )
        if code in (errno.EPERM, errno.EACCES):
            return SourceError(
                f"permission denied opening CAN interface {iface}: allow AF_CAN "
                "(RestrictAddressFamilies=AF_CAN AF_UNIX in the unit)"
            )
    return SourceError(f"cannot open CAN interface {iface} ({interface}): {exc}")


class CanSource:
    """One supervised bus: ``open()`` once (may raise), ``run()`` until cancelled, ``close()``."""

    def __init__(
        self,
        factory: BusFactory,
        on_frame: FrameHandler,
        *,
        name: str,
        backoff: Backoff = DEFAULT_BACKOFF,
        sleep: Sleep = asyncio.sleep,
        thread_poll_s: float = 0.1,
        link_probe: LinkProbe | None = None,
        hold_s: float = 0.0,
    ) -> None:
        self.factory = factory
        self._on_frame = on_frame
        self.name = name
        self._poll_s = thread_poll_s
        self._hold_s = hold_s
        self._log = get_logger("can", iface=name)
        self.supervisor = Supervisor(
            "can",
            self,
            self._log,
            retry_on=(OSError, can.CanError),
            backoff=backoff,
            sleep=sleep,
            probe=link_probe,
        )
        self.bus: can.BusABC | None = None
        self.frames = 0
        self.error_frames = 0
        # A controller comes up error-active with its link; error frames say otherwise.
        self.bus_state = BusState.ERROR_ACTIVE
        self.bus_state_changes: Counter[BusState] = Counter()  # entries into each state
        self.last_frame_monotonic: float | None = None
        self._fd: int | None = None
        # While the descriptor is held (unwatched after a drain): the timer that drains it again.
        self._release: asyncio.TimerHandle | None = None
        self._watching = False
        self._drained_at = 0.0  # loop time of the last drain: the rate its frames came at
        self._read_at = 0.0  # loop time of the last drain that read a frame
        self._hold_now_s = HOLD_MIN_S
        self._serving: tuple[can.BusABC, int, Callable[[BaseException], None]] | None = None
        self._thread: threading.Thread | None = None
        self._stop_thread: threading.Event | None = None

    @property
    def state(self) -> SourceState:
        return self.supervisor.state

    @property
    def failures(self) -> int:
        return self.supervisor.failures

    @property
    def reconnects(self) -> int:
        return self.supervisor.reconnects

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """The first open; its exception is the caller's to report (the daemon must not start)."""
        self.bus = self.factory()
        self.supervisor.state = SourceState.UP

    async def run(self) -> NoReturn:
        """Serve the bus; on failure close and re-create it with backoff. Runs until cancelled."""
        if self.bus is None:
            raise RuntimeError("CanSource.run() before open()")
        await self.supervisor.run()

    async def close(self) -> None:
        await self.drop()
        self.supervisor.state = SourceState.CLOSED

    # -- the supervised link (supervisor.Link) --------------------------------------------

    async def serve(self) -> BaseException:
        """Hand frames to on_frame until the bus fails; return what it failed with."""
        bus = self.bus
        if bus is None:
            raise RuntimeError("CanSource.serve() without a bus")
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[BaseException] = loop.create_future()

        def fail(exc: BaseException) -> None:
            if not failed.done():
                failed.set_result(exc)

        fd = _fileno(bus)
        if fd is not None:
            self._fd = fd
            self._serving = (bus, fd, fail)
            loop.add_reader(fd, self._drain, bus, fd, fail)
            self._watching = True
        else:
            self._stop_thread = stop = threading.Event()
            self._thread = threading.Thread(
                target=self._pump,
                args=(bus, loop, stop, fail),
                daemon=True,
                name=f"canspoofd CAN reader {self.name}",
            )
            self._thread.start()
        return await failed

    async def drop(self) -> None:
        """Stop reading and shut the bus down (a dead interface may fail to: it is gone anyway)."""
        bus, self.bus = self.bus, None
        self._unwatch()
        if self._thread is not None and self._stop_thread is not None:
            self._stop_thread.set()
            # The thread wakes within thread_poll_s; join it off the loop so frames elsewhere
            # keep flowing.
            await asyncio.to_thread(self._thread.join, 2.0 * self._poll_s + 1.0)
            self._thread = self._stop_thread = None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:
                self._log.debug("can_shutdown_failed", error=str(exc))

    def reopen(self) -> Mapping[str, object]:
        self.bus = self.factory()
        # Bringing the link back up restarts its controller, and no error frame will say so.
        self._set_bus_state(BusState.ERROR_ACTIVE, "reopened")
        return {}

    # -- reading --------------------------------------------------------------------------

    def catch_up(self) -> None:
        """Hand over the frames queued while the descriptor is held, now."""
        if self._release is not None and self._serving is not None:
            self._release.cancel()
            self._drain(*self._serving, timed=False)

    def _drain(
        self,
        bus: can.BusABC,
        fd: int,
        fail: Callable[[BaseException], None],
        *,
        timed: bool = True,
    ) -> None:
        """Read what the socket holds (up to DRAIN_BATCH reads), then hold the descriptor:
        unwatched, with a timer to drain it again (see READ_HOLD_S). A hold that brought nothing
        watches it again, and a full batch keeps it watched (a flood is read as fast as the loop
        allows).

        ``recv(0)`` returning None does not say the socket is empty: where python-can filters in
        the process (not the kernel), it gives up at the first frame its filters drop. So the
        descriptor itself is asked, and the frames it still has are read too.
        """
        self._release = None
        reads = 0  # datagrams taken off the socket, each delivered or dropped by python-can
        while reads < DRAIN_BATCH:
            try:
                msg = bus.recv(0)
            except Exception as exc:  # any recv failure means this bus is done: re-create it
                # The fd stays readable: stop the callbacks.
                self._unwatch()
                fail(exc)
                return
            if msg is None:
                # Unheld, a descriptor still readable calls this again; no syscall is spent asking.
                if self._hold_s <= 0.0 or not _readable(fd):
                    break
            else:
                self._deliver(msg)
            reads += 1
        if self._fd != fd or self._hold_s <= 0.0:
            return  # a handler dropped the bus meanwhile, or each frame is read at once
        loop = asyncio.get_running_loop()
        now = loop.time()
        since_s, self._drained_at = now - self._drained_at, now
        if reads:
            self._read_at = now
        elif now - self._read_at > QUIET_S:
            self._hold_now_s = HOLD_MIN_S  # a quiet bus: whatever comes next, start short
        if reads >= DRAIN_BATCH or self._hold_s <= 0.0 or not (reads or not timed):
            if not self._watching:
                loop.add_reader(fd, self._drain, bus, fd, fail)
                self._watching = True
            return
        if self._watching:
            loop.remove_reader(fd)
            self._watching = False
        if reads:
            # No longer than HOLD_FRAMES take at the rate just seen, and at most twice the last.
            self._hold_now_s = min(
                self._hold_s, HOLD_FRAMES * since_s / reads, 2.0 * self._hold_now_s
            )
        self._release = loop.call_later(self._hold_now_s, self._drain, bus, fd, fail)

    def _unwatch(self) -> None:
        """Stop reading the descriptor: neither watched nor held."""
        if self._release is not None:
            self._release.cancel()
            self._release = None
        if self._fd is not None and self._watching:
            with contextlib.suppress(ValueError, OSError, RuntimeError):
                asyncio.get_running_loop().remove_reader(self._fd)
        self._fd, self._serving, self._watching = None, None, False

    def _pump(
        self,
        bus: can.BusABC,
        loop: asyncio.AbstractEventLoop,
        stop: threading.Event,
        fail: Callable[[BaseException], None],
    ) -> None:
        """Reader thread for buses without a file descriptor; never touches loop state directly."""
        try:
            while not stop.is_set():
                try:
                    msg = bus.recv(self._poll_s)
                except Exception as exc:
                    if not stop.is_set():
                        loop.call_soon_threadsafe(fail, exc)
                    return
                if msg is not None and not stop.is_set():
                    loop.call_soon_threadsafe(self._deliver, msg)
        except RuntimeError:
            return  # the loop closed under us during shutdown

    def _deliver(self, msg: can.Message) -> None:
        self.frames += 1
        self.last_frame_monotonic = time.monotonic()
        self.supervisor.progressed()
        if msg.is_error_frame:
            self.error_frames += 1
            reported = bus_state_of(msg)
            if reported is not None:
                self._set_bus_state(*reported)
        try:
            self._on_frame(msg)
        except Exception:  # a handler bug is not a bus failure; keep reading
            self._log.exception("can_frame_handler_failed")

    def _set_bus_state(self, state: BusState, cause: str) -> None:
        if state is self.bus_state:
            return  # a controller repeats its state on every error: log the change only
        log = self._log.info if state is BusState.ERROR_ACTIVE else self._log.warning
        log("can_bus_state", old=self.bus_state.value, new=state.value, cause=cause)
        self.bus_state = state
        self.bus_state_changes[state] += 1


def _readable(fd: int) -> bool:
    try:
        return bool(select.select([fd], [], [], 0.0)[0])
    except (OSError, ValueError):
        return False  # closed under us: the next recv says how


def _fileno(bus: can.BusABC) -> int | None:
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def open_can_source(
    iface: str,
    interface: str,
    on_frame: FrameHandler,
    *,
    filters: list[dict[str, Any]] | None,
    backoff: Backoff = DEFAULT_BACKOFF,
    factory: BusFactory | None = None,
) -> CanSource:
    """Check and open the bus at start-up; a failure is a one-line SourceError."""
    log = get_logger("can", iface=iface)
    if factory is None and interface == "socketcan" and link_exists(iface) is False:
        raise open_error(iface, interface, OSError(errno.ENODEV, "no such device"))
    probe = (
        (lambda: link_is_up(iface))
        if interface == "socketcan" and link_exists(iface) is not None
        else None
    )
    source = CanSource(
        factory or _startup_factory(iface, interface, filters),
        on_frame,
        name=iface,
        backoff=backoff,
        link_probe=probe,
    )
    try:
        source.open()
    except (OSError, can.CanError, ValueError) as exc:
        raise open_error(iface, interface, exc) from None
    # From now on a missing or down link is an outage to wait out, not a start-up error.
    source.factory = factory or make_bus_factory(iface, interface, filters)
    if interface == "socketcan":
        try:
            _require_link_up(iface)
        except OSError as exc:
            log.warning("can_link_down_at_start", error=str(exc))
    log.info("can_open", interface=interface, filters=len(filters or ()))
    return source


def _startup_factory(
    iface: str, interface: str, filters: list[dict[str, Any]] | None
) -> BusFactory:
    # At start-up a down link is fine (it may come up with the ignition): only its absence is fatal.
    return lambda: can.Bus(channel=iface, interface=interface, can_filters=filters)
