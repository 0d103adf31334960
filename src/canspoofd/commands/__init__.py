"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import calibrate, demo, evaluate, live, replay

COMMANDS = (replay, calibrate, demo, evaluate)

__all__ = ["COMMANDS", "live"]
