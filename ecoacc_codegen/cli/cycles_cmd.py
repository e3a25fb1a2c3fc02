"""``ecoacc cycles``: the built-in drive cycles (or user CSVs) and their key figures."""

from __future__ import annotations

import argparse

from ..config import load_config
from ..cycles import SPEED_COLUMN, TIME_COLUMN, list_cycles, load_cycle
from ..fileio import write_text_atomic
from ..model import build_models
from ..simulation.simulator import vehicle_top_speed_mps
from ..simulation.trip import trip_end_braking
from ..stop_and_go import STOP_AND_GO_DURATION_S, STOP_AND_GO_SEED, stop_and_go_speeds
from ..tables import Column, text_table


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "cycles",
        parents=[common],
        help="list drive cycles",
        description="List the built-in drive cycles, or check user CSV files "
        "(columns time_s,speed_mps) and show their figures. Notes say where a cycle asks "
        "for more than the vehicle's top speed, and where it does not end at rest (the "
        "trip protocol then brakes the front car to rest at [simulation] "
        "trip_end_decel_mps2).",
    )
    parser.add_argument("files", nargs="*", metavar="CYCLE", help="cycle names or CSV paths")
    parser.add_argument(
        "--stop-and-go",
        metavar="FILE.csv",
        help="write a synthetic urban stop-and-go trace there instead (the built-in stopgo is "
        f"--seed {STOP_AND_GO_SEED} --duration {STOP_AND_GO_DURATION_S})",
    )
    parser.add_argument(
        "--seed", type=int, default=STOP_AND_GO_SEED, help="--stop-and-go: the draw's seed"
    )
    parser.add_argument(
        "--duration",
        type=_duration_s,
        default=STOP_AND_GO_DURATION_S,
        metavar="SECONDS",
        help="--stop-and-go: the trace's length, whole seconds, at least 120 (default: "
        "%(default)s)",
    )
    parser.set_defaults(handler=_run)


def _duration_s(text: str) -> int:
    value = int(text)
    if value < 120:
        raise argparse.ArgumentTypeError(f"must be at least 120 s, got {value}")
    return value


def _run(args: argparse.Namespace) -> int:
    if args.stop_and_go:
        speeds = stop_and_go_speeds(args.seed, args.duration)
        rows = "".join(f"{t},{v:g}\n" for t, v in enumerate(speeds))
        path = write_text_atomic(args.stop_and_go, f"{TIME_COLUMN},{SPEED_COLUMN}\n{rows}")
        args.files = [str(path)]
    config = load_config(args.config)
    top_speed = vehicle_top_speed_mps(build_models(config), config)
    rows, notes = [], []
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
        if cycle.speed_mps.max() > top_speed:
            notes.append(
                f"note: {cycle.name} asks for up to {cycle.speed_mps.max():.1f} m/s, beyond the "
                f"vehicle's top speed of {top_speed:.1f} m/s"
            )
        braking = trip_end_braking(cycle, config.simulation.trip_end_decel_mps2)
        if braking is not None:
            notes.append(f"note: {braking.describe(cycle.name)}")
    columns = (
        Column("cycle", "cycle"),
        Column("duration_s", "duration [s]", ".0f"),
        Column("distance_m", "distance [m]", ".1f"),
        Column("max_speed_mps", "max speed [m/s]", ".2f"),
        Column("source", "source"),
    )
    print(text_table(rows, columns))
    for note in notes:
        print(note)
    return 0
