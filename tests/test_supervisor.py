"""The reconnect supervisor the CAN bus and the GPS port share: counts, log lines, backoff, stop."""

from __future__ import annotations

import asyncio
import errno
from collections.abc import Mapping

import pytest
from structlog.testing import capture_logs

from canspoofd.log import get_logger
from canspoofd.model.backoff import Backoff
from canspoofd.sources.supervisor import SourceState, Supervisor, errno_of


class FlakyLink:
    """Serves until told to fail; each re-open raises the next planned error, if any."""

    def __init__(self) -> None:
        self.failure: asyncio.Queue[BaseException] = asyncio.Queue()
        self.reopen_errors: list[OSError] = []
        self.dropped = 0
        self.opened = 0

    async def serve(self) -> BaseException:
        return await self.failure.get()

    async def drop(self) -> None:
        self.dropped += 1

    def reopen(self) -> Mapping[str, object]:
        if self.reopen_errors:
            raise self.reopen_errors.pop(0)
        self.opened += 1
        return {"device": f"/dev/ttyUSB{self.opened}"}


def test_an_outage_is_counted_logged_and_backed_off_until_input_flows() -> None:
    delays: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        delays.append(seconds)
        await asyncio.sleep(0)

    async def main() -> None:
        link = FlakyLink()
        supervisor = Supervisor(
            "gps",
            link,
            get_logger("gps"),
            retry_on=(OSError,),
            backoff=Backoff(1.0, 4.0),
            sleep=fake_sleep,
        )
        supervisor.state = SourceState.UP
        with capture_logs() as logs:
            task = asyncio.create_task(supervisor.run())
            link.reopen_errors = [OSError(errno.ENOENT, "gone"), OSError(errno.ENOENT, "gone")]
            await link.failure.put(OSError(errno.EIO, "Input/output error"))
            while supervisor.reconnects < 1:
                await asyncio.sleep(0)
            assert delays == [1.0, 2.0, 4.0] and supervisor.state is SourceState.UP
            # Up again but no input yet: the next outage goes on from the cap.
            await link.failure.put(EOFError("end of file"))
            while supervisor.reconnects < 2:
                await asyncio.sleep(0)
            assert delays[3:] == [4.0]
            supervisor.progressed()  # input flowed: the next outage starts short
            await link.failure.put(EOFError("end of file"))
            while supervisor.reconnects < 3:
                await asyncio.sleep(0)
            assert delays[4:] == [1.0]
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        assert task.cancelled()
        assert supervisor.failures == 3 and link.dropped == 3
        kinds = [entry["event"] for entry in logs]
        assert kinds[:4] == ["gps_down", "gps_reopen_failed", "gps_reopen_failed", "gps_up"]
        assert logs[0]["errno"] == errno.EIO
        assert logs[1]["errno"] == errno.ENOENT and logs[1]["next_retry_s"] == 2.0
        assert logs[3]["device"] == "/dev/ttyUSB1" and logs[3]["attempts"] == 3

    asyncio.run(asyncio.wait_for(main(), 10))


def test_an_error_not_retried_ends_the_loop() -> None:
    """Only the listed errors mean 'not yet'; anything else is a bug for the daemon to report."""

    async def main() -> None:
        link = FlakyLink()
        link.reopen_errors = [PermissionError(errno.EACCES, "denied")]

        async def no_sleep(seconds: float) -> None:
            await asyncio.sleep(0)

        supervisor = Supervisor(
            "can", link, get_logger("can"), retry_on=(FileNotFoundError,), sleep=no_sleep
        )
        await link.failure.put(OSError(errno.ENETDOWN, "down"))
        with capture_logs() as logs, pytest.raises(PermissionError):
            await supervisor.run()
        assert supervisor.state is SourceState.DOWN and supervisor.reconnects == 0
        assert [entry["event"] for entry in logs] == ["can_down"]

    asyncio.run(asyncio.wait_for(main(), 10))


def test_errno_is_found_where_python_can_keeps_it() -> None:
    class CanLike(Exception):
        error_code = errno.ENETDOWN

    wrapped = RuntimeError("wrapped")
    wrapped.__cause__ = OSError(errno.ENODEV, "no device")
    assert errno_of(OSError(errno.EIO, "x")) == errno.EIO
    assert errno_of(CanLike()) == errno.ENETDOWN
    assert errno_of(wrapped) == errno.ENODEV
    assert errno_of(ValueError("none")) is None
