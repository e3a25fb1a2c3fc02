"""``ecoacc cycles``: the built-in drive cycles (or user CSVs) and their key figures."""

from __future__ import annotations

import argparse

from ..config import load_config
from ..cycles import list_cycles, load_cycle
from ..tables import Column, text_table


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "cycles",
        parents=[common],
        help="list drive cycles",
        description="List the built-in drive cycles, or check user CSV files "
        "(columns time_s,speed_mps) and show their figures.",
    )
    parser.add_argument("files", nargs="*", metavar="CYCLE", help="cycle names or CSV paths")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    load_config(args.config)  # validated like everywhere, though cycles need none of it
    rows = []
    for spec in args.files or list_cycles():
        cycle = load_cycle(spec)
        rows.append(
            {
                "cycle": cycle.name,
                "duration_s": cycle.duration_s,
                "distance_m": cycle.distance_m,
                "max_speed_mps": float(cycle.speed_mps.max()),
                "source": cycle.source,
            }
        )
    columns = (
        Column("cycle", "cycle"),
        Column("duration_s", "duration [s]", ".0f"),
        Column("distance_m", "distance [m]", ".1f"),
        Column("max_speed_mps", "max speed [m/s]", ".2f"),
        Column("source", "source"),
    )
    print(text_table(rows, columns))
    return 0
