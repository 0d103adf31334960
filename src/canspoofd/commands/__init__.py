"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import calibrate, demo, encode_openxc, evaluate, live, replay, simulate

COMMANDS = (replay, calibrate, demo, evaluate, simulate, encode_openxc)

__all__ = ["COMMANDS", "live"]
