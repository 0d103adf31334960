"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import calibrate, demo, live, replay

COMMANDS = (replay, calibrate, demo)

__all__ = ["COMMANDS", "live"]
