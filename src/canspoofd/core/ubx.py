"""u-blox UBX integrity messages to ``ReceiverStatus``, decoded by pyubx2.

The receiver's own view of its signals (u-blox M8/M9/M10 interface descriptions):

- NAV-STATUS ``spoofDetState``: 0 unknown or deactivated, 1 no spoofing indicated, 2 spoofing
  indicated, 3 multiple spoofing indications (here: ``affirmed``);
- SEC-SIG ``spoofingState``: 0 unknown, 1 no spoofing, 2 indicated, 3 affirmed, and
  ``jammingState``: 0 unknown, 1 no jamming, 2 warning, 3 critical; each only where its
  detection is enabled (``spfDetEnabled``, ``jamDetEnabled``), unknown otherwise;
- MON-HW ``jammingState`` (0 unknown or disabled, 1 ok, 2 warning, 3 critical) and ``jamInd``
  (0-255); MON-RF the same per RF block, of which the worst is taken.

The interference monitor is off by default in u-blox receivers, so the jamming fields read
unknown until it is enabled (UBX-CFG-ITFM). Any other UBX message says nothing of integrity
(None). Every field is the spoofer's to write: only the values the specification defines are
taken, anything else is ``UbxRejected``.
"""

from __future__ import annotations

from typing import Any

from canspoofd.errors import UbxRejected, UbxUnavailable
from canspoofd.model.samples import JammingFlag, ReceiverStatus, SpoofingFlag

SPOOFING: tuple[SpoofingFlag, ...] = ("unknown", "none", "indicated", "affirmed")
JAMMING: tuple[JammingFlag, ...] = ("unknown", "ok", "warning", "critical")
MESSAGES = ("NAV-STATUS", "SEC-SIG", "MON-HW", "MON-RF")


# Payload lengths of the messages read (pyubx2 pads a short payload with zeros, which would read
# as "unknown"): NAV-STATUS and MON-HW are fixed; SEC-SIG version 1 is 12 bytes, later versions
# longer; MON-RF is 4 bytes and 24 per RF block.
PAYLOAD_BYTES = {"NAV-STATUS": 16, "MON-HW": 60}
SEC_SIG_MIN_BYTES = 12
MON_RF_HEAD_BYTES, MON_RF_BLOCK_BYTES = 4, 24


def decode_ubx(frame: bytes, time: float) -> ReceiverStatus | None:
    """One whole UBX frame (sync to checksum) received at ``time``."""
    message = _parse(frame)
    identity = str(getattr(message, "identity", ""))
    if identity in MESSAGES:
        _check_length(identity, len(frame) - 8, message)
    if identity == "NAV-STATUS":
        return ReceiverStatus(time, identity, spoofing=_flag(message, "spoofDetState", SPOOFING))
    if identity == "SEC-SIG":
        spoofing: SpoofingFlag = "unknown"
        jamming: JammingFlag = "unknown"
        if _on(message, "spfDetEnabled"):
            spoofing = _flag(message, "spoofingState", SPOOFING)
        if _on(message, "jamDetEnabled"):
            jamming = _flag(message, "jammingState", JAMMING)
        return ReceiverStatus(time, identity, spoofing=spoofing, jamming=jamming)
    if identity == "MON-HW":
        return ReceiverStatus(
            time,
            identity,
            jamming=_flag(message, "jammingState", JAMMING),
            jam_indicator=_byte(message, "jamInd"),
        )
    if identity == "MON-RF":
        blocks = _int(message, "nBlocks")
        if blocks < 1:
            return None
        states = [_flag(message, f"jammingState_{k:02d}", JAMMING) for k in range(1, blocks + 1)]
        levels = [_byte(message, f"jamInd_{k:02d}") for k in range(1, blocks + 1)]
        return ReceiverStatus(
            time,
            identity,
            jamming=max(states, key=JAMMING.index),
            jam_indicator=max(levels),
        )
    return None


def _check_length(identity: str, size: int, message: Any) -> None:
    if identity == "SEC-SIG":
        ok = size >= SEC_SIG_MIN_BYTES
    elif identity == "MON-RF":
        ok = size == MON_RF_HEAD_BYTES + MON_RF_BLOCK_BYTES * _int(message, "nBlocks")
    else:
        ok = size == PAYLOAD_BYTES[identity]
    if not ok:
        raise UbxRejected("malformed", f"{identity} with a payload of {size} bytes")


def _parse(frame: bytes) -> Any:
    try:
        from pyubx2 import UBXReader
    except ImportError:
        raise UbxUnavailable(
            "UBX messages on the GPS port need pyubx2: pip install 'canspoofd[ubx]'"
        ) from None
    try:
        return UBXReader.parse(frame)
    except Exception as exc:  # pyubx2 raises several parse and type errors on a bad payload
        raise UbxRejected("malformed", f"{type(exc).__name__}: {exc}") from None


def _int(message: Any, name: str) -> int:
    value = getattr(message, name, None)
    if not isinstance(value, int) or isinstance(value, bool):
        raise UbxRejected("missing_field", f"{getattr(message, 'identity', '?')} has no {name}")
    return value


def _byte(message: Any, name: str) -> int:
    value = _int(message, name)
    if not 0 <= value <= 255:
        raise UbxRejected("out_of_range", f"{name} = {value}")
    return value


def _on(message: Any, name: str) -> bool:
    return _int(message, name) == 1


def _flag(message: Any, name: str, names: tuple[str, ...]) -> Any:
    value = _int(message, name)
    if not 0 <= value < len(names):
        raise UbxRejected("out_of_range", f"{name} = {value}")
    return names[value]
