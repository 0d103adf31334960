"""Writing candump -L logs: one line per frame, ``(seconds.micros) iface ID#DATA``.

This is can-utils' log format (lib.c ``sprint_canframe``: an 11-bit ID as 3
hex digits, a 29-bit ID as 8), which ``canplayer`` plays onto a bus and
``sources.logs.read_candump`` reads back. python-can's ``CanutilsLogWriter``
writes the same line followed by a direction flag (`` R`` or `` T``, since
python-can 4.1, hardbyte/python-can#1244), which candump itself does not
write (can-utils declined it, linux-can/can-utils#213) and which other
tools, Wireshark's import among them, do not read (hardbyte/python-can#1487).
The writer has no option to leave it out, so the line is formatted here, from
integer microseconds, where no float rounding can move a stamp.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from canspoofd.sources.logs import CAN_SFF_MASK


@dataclass(frozen=True, slots=True)
class CanFrame:
    """A classic CAN data frame as a log holds it; an ID above 11 bits is a 29-bit one."""

    time_us: int  # UNIX time, microseconds
    frame_id: int
    data: bytes


def candump_line(frame: CanFrame, interface: str) -> str:
    seconds, micros = divmod(frame.time_us, 1_000_000)
    width = 8 if frame.frame_id > CAN_SFF_MASK else 3
    frame_id, data = f"{frame.frame_id:0{width}X}", frame.data.hex().upper()
    return f"({seconds}.{micros:06d}) {interface} {frame_id}#{data}"


def write_candump(path: Path, frames: Iterable[CanFrame], interface: str) -> None:
    """The frames, in the order given, as a candump -L log at ``path``."""
    with path.open("w") as handle:
        for frame in frames:
            handle.write(candump_line(frame, interface) + "\n")
