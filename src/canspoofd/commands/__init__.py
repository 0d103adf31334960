"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import live, replay

COMMANDS = (replay,)

__all__ = ["COMMANDS", "live"]
