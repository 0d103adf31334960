"""Specific failures, each with a message that says what to do."""


class CanspoofdError(Exception):
    """Base of every error canspoofd reports to the user as one line."""


class ProfileError(CanspoofdError):
    """The vehicle profile is missing, unreadable or invalid."""


class DbcError(ProfileError):
    """The DBC, or a message or signal the profile names, does not exist."""


class CalibrationError(CanspoofdError):
    """A drive cannot support a fit (too short, too straight, no GPS)."""


class SourceError(CanspoofdError):
    """An input (CAN interface, serial port, log file) cannot be opened."""


class GpsOffsetError(CanspoofdError):
    """A replayed drive does not show the offset between its GPS and CAN clocks."""


class NmeaRejected(Exception):
    """One NMEA sentence was rejected; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class UbxRejected(Exception):
    """One UBX message was rejected; ``reason`` is the counter it goes to (``ubx_<reason>``)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class UbxUnavailable(CanspoofdError):
    """UBX messages arrived, and pyubx2, which decodes them, is not installed."""


class FrameRejected(Exception):
    """One CAN frame was rejected; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
