"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import (
    batch,
    bridge,
    calibrate,
    demo,
    encode_openxc,
    evaluate,
    live,
    replay,
    simulate,
    vehicles,
)

COMMANDS = (replay, batch, calibrate, demo, evaluate, simulate, encode_openxc, vehicles, bridge)

__all__ = ["COMMANDS", "live"]
