"""One module per subcommand; each adds its own parser."""

from canspoofd.commands import (
    batch,
    bridge,
    calibrate,
    commission,
    demo,
    encode_openxc,
    evaluate,
    live,
    replay,
    simulate,
    vehicles,
)

COMMANDS = (
    replay,
    batch,
    calibrate,
    commission,
    demo,
    evaluate,
    simulate,
    encode_openxc,
    vehicles,
    bridge,
)

__all__ = ["COMMANDS", "live"]
