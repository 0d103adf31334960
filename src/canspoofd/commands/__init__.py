"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import calibrate, demo, evaluate, live, replay, simulate

COMMANDS = (replay, calibrate, demo, evaluate, simulate)

__all__ = ["COMMANDS", "live"]
