"""canspoofd vehicles: the opendbc platforms ``--vehicle`` can build a profile for."""

from __future__ import annotations

import argparse

from canspoofd.vehicles.presets import presets


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "vehicles",
        help="list the opendbc platforms --vehicle supports",
        description="The platforms --vehicle PLATFORM builds a profile for, from opendbc's "
        "CarSpecs (wheelbase, steering ratio) and powertrain DBC, with the messages the preset "
        "reads speed and steering-wheel angle from. Needs pip install 'canspoofd[opendbc]'.",
    )
    parser.add_argument("--brand", default=None, help="only this brand (toyota, honda, ...)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rows = [p for p in presets() if args.brand is None or p.brand == args.brand.lower()]
    header = ("platform", "brand", "wheelbase_m", "steering_ratio", "dbc", "speed", "steering")
    table = [header] + [
        (
            p.platform,
            p.brand,
            f"{p.wheelbase_m:.3f}",
            f"{p.steering_ratio:.2f}",
            p.dbc,
            f"{p.mapping.speed.message}.{p.mapping.speed.signal}",
            f"{p.mapping.steering.message}.{p.mapping.steering.signal}",
        )
        for p in rows
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    return 0
