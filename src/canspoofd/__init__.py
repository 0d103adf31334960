"""canspoofd: GPS spoofing detection from authenticated CAN speed and steering."""

__version__ = "0.1.0"
