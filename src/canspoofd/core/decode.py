"""CAN frames to speed and steering samples, through the profile's DBC.

Units and sign are normalised here: m/s, and steering-wheel radians positive
to the left. Calibration (offset, speed scale) is the estimator's business.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cantools
import cantools.database

from canspoofd.errors import DbcError, FrameRejected
from canspoofd.model.profile import SignalSpec, VehicleProfile
from canspoofd.model.samples import CanSample, SpeedSample, SteeringSample


def load_dbc(path: Path, *, strict: bool = True) -> cantools.database.Database:
    try:
        db = cantools.database.load_file(str(path), strict=strict)
    except FileNotFoundError:
        raise DbcError(
            f"DBC file {path} does not exist: fix [can] dbc in the profile "
            "(it is relative to the profile file)"
        ) from None
    except Exception as exc:  # cantools raises several parser error types
        hint = " (third-party DBCs often need strict = false under [can])" if strict else ""
        raise DbcError(f"cannot load DBC {path}: {exc}{hint}") from None
    if not isinstance(db, cantools.database.Database):
        raise DbcError(f"{path} is not a DBC database")
    return db


@dataclass(frozen=True, slots=True)
class _Binding:
    frame_id: int
    message: cantools.database.Message
    signals: tuple[str, ...]
    scale: float
    is_speed: bool
    sign: str | None = None


class FrameDecoder:
    """Decodes exactly the two messages a profile names; everything else is 'unknown_id'.

    A message is its ID *and* its ID format: an 11-bit 0x1F4 and a 29-bit 0x000001F4 are different
    frames on the bus (ISO 11898-1), so a frame whose format is not its message's is 'unknown_id'.
    """

    def __init__(self, profile: VehicleProfile) -> None:
        self._db = load_dbc(profile.dbc_path, strict=profile.dbc_strict)
        bindings = [
            self._bind(profile.speed, is_speed=True, where="can.speed"),
            self._bind(profile.steering, is_speed=False, where="can.steering"),
        ]
        self._by_id = {(b.frame_id, b.message.is_extended_frame): b for b in bindings}
        if len(self._by_id) == 1:
            raise DbcError(
                "speed and steering use the same message; canspoofd needs one message each"
            )

    def _bind(self, spec: SignalSpec, *, is_speed: bool, where: str) -> _Binding:
        try:
            message = self._db.get_message_by_name(spec.message)
        except KeyError:
            known = [m.name for m in self._db.messages]
            raise DbcError(
                f"[{where}] message '{spec.message}' is not in the DBC, "
                f"among its {len(known)} messages{_closest(spec.message, known)}"
            ) from None
        names = {s.name for s in message.signals}
        for signal in (*spec.signals, *((spec.sign,) if spec.sign else ())):
            if signal not in names:
                raise DbcError(
                    f"[{where}] signal '{signal}' is not in message '{spec.message}'"
                    f"{_closest(signal, names)} (it has: {', '.join(sorted(names))})"
                )
        return _Binding(message.frame_id, message, spec.signals, spec.scale, is_speed, spec.sign)

    def can_filters(self) -> list[dict[str, int | bool]]:
        """Kernel receive filters for exactly the profile's messages."""
        filters: list[dict[str, int | bool]] = []
        for (frame_id, _), binding in self._by_id.items():
            extended = binding.message.is_extended_frame
            mask = 0x1FFFFFFF if extended else 0x7FF
            filters.append({"can_id": frame_id, "can_mask": mask, "extended": extended})
        return filters

    def knows(self, frame_id: int, is_extended: bool = False) -> bool:
        """Whether ``decode`` would take the frame past 'unknown_id': one of the two messages."""
        return (frame_id, is_extended) in self._by_id

    def decode(
        self, frame_id: int, data: bytes, time: float, *, is_extended: bool = False
    ) -> CanSample:
        """One frame to one sample; raises FrameRejected with the counter to bump.

        Only finite samples come out: a float signal (IEEE 754 in the DBC) can carry NaN or inf,
        and any signal can overflow once scaled, and both are 'undecodable'. A non-finite ``time``
        is 'time_invalid', the readers' reason for the same fault.
        """
        if not math.isfinite(time):
            raise FrameRejected("time_invalid", f"frame 0x{frame_id:X} stamped {time!r}")
        binding = self._by_id.get((frame_id, is_extended))
        if binding is None:
            raise FrameRejected("unknown_id", unknown_id_detail(frame_id, is_extended))
        if len(data) < binding.message.length:
            raise FrameRejected(
                "wrong_dlc",
                f"{binding.message.name} has {len(data)} bytes, needs {binding.message.length}",
            )
        try:
            values = binding.message.decode(
                bytes(data[: binding.message.length]), decode_choices=False, scaling=True
            )
        except Exception as exc:  # cantools raises DecodeError and friends
            raise FrameRejected("undecodable", f"{binding.message.name}: {exc}") from None
        if not isinstance(values, dict):  # a container message decodes to its parts, not to signals
            raise FrameRejected("undecodable", f"{binding.message.name} is a container message")
        raw = 0.0
        for name in binding.signals:
            value = values.get(name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FrameRejected("undecodable", f"{binding.message.name}.{name} = {value!r}")
            raw += float(value)
        if binding.sign is not None:
            flag = values.get(binding.sign)
            if flag not in (0, 1):
                raise FrameRejected(
                    "undecodable", f"{binding.message.name}.{binding.sign} = {flag!r}, not 0 or 1"
                )
            if flag == 1:
                raw = -raw
        si = raw * binding.scale
        if not math.isfinite(si):
            raise FrameRejected("undecodable", f"{binding.message.name} = {si!r} after scaling")
        if binding.is_speed:
            return SpeedSample(time=time, speed_mps=si)
        return SteeringSample(time=time, steering_wheel_rad=si)


def unknown_id_detail(frame_id: int, is_extended: bool) -> str:
    """What an 'unknown_id' rejection says of the frame: its ID and ID format."""
    return f"0x{frame_id:X} ({'29' if is_extended else '11'}-bit)"


def _closest(name: str, known: Iterable[str]) -> str:
    """' (did you mean 'X'?)' for the known name most like ``name``, or nothing."""
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def encode_speed_and_steering(
    db: cantools.database.Database,
    profile: VehicleProfile,
    *,
    speed_mps: float | None = None,
    steering_wheel_rad: float | None = None,
    extra: dict[str, float] | None = None,
) -> tuple[int, bytes]:
    """The inverse of FrameDecoder.decode for the simulator and encoders: one frame."""
    if (speed_mps is None) == (steering_wheel_rad is None):
        raise ValueError("encode exactly one of speed_mps, steering_wheel_rad")
    if speed_mps is not None:
        spec, physical = profile.speed, speed_mps
    else:
        assert steering_wheel_rad is not None  # exactly one was given
        spec, physical = profile.steering, steering_wheel_rad
    value = physical / spec.scale
    message = db.get_message_by_name(spec.message)
    signal = message.get_signal_by_name(spec.signal)
    lo = signal.minimum if signal.minimum is not None else -float("inf")
    hi = signal.maximum if signal.maximum is not None else float("inf")
    fields = {s.name: (s.minimum or 0) if (s.minimum or 0) > 0 else 0 for s in message.signals}
    fields.update(extra or {})
    if spec.sign is not None:
        # Sign-magnitude: the magnitude in the signal, its sign in a bit of its own.
        fields[spec.sign] = 1 if value < 0 else 0
        value = abs(value)
    value = min(max(value, lo), hi)
    if spec.add:
        # A coarse part plus a fine part (Toyota: 1.5 deg + 0.1 deg): the coarse signal takes
        # whole steps, the first added signal the remainder, within its own range.
        step = signal.scale or 1.0
        coarse = round(value / step) * step
        fine = message.get_signal_by_name(spec.add[0])
        rest = value - coarse
        fine_lo = fine.minimum if fine.minimum is not None else -float("inf")
        fine_hi = fine.maximum if fine.maximum is not None else float("inf")
        fields[spec.add[0]] = min(max(rest, fine_lo), fine_hi)
        value = coarse
    fields[spec.signal] = value
    return message.frame_id, message.encode(fields, scaling=True, strict=False)
