"""``ecoacc hil``: the exported C as an ECU process on SocketCAN, against the Python plant."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..config import config_from_mapping, load_config
from ..errors import EcoAccError
from ..hil.uml import want_uml
from ..tables import EVALUATION_COLUMNS, Column, text_table
from .common import split_names

HIL_COLUMNS = (
    Column("frames_tx", "tx"),
    Column("frames_rx", "rx"),
    Column("latency_median_ms", "latency median [ms]", ".3f"),
    Column("latency_p99_ms", "p99 [ms]", ".3f"),
    Column("deadline_misses", "deadline misses"),
    Column("fallback_s", "fallback [s]", ".1f"),
)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "hil",
        parents=[common],
        help="run an exported controller as an ECU process over SocketCAN (vcan0)",
        description="Hardware-in-the-loop over virtual SocketCAN: builds generated/ecu "
        "(the exported controller core plus Linux CAN I/O), starts it, drives the plant "
        "shim (front vehicle from the cycle, host dynamics with the plant energy model at "
        "[hil] plant_substeps per control period) over the bus with the frames of "
        "hil/ecoacc.dbc (CRC-8 + alive counter), stops the ECU, runs the same C in the "
        "software loop and compares. Prints the evaluate metrics plus frames, latency, "
        "deadline misses, drops per reason, time in fallback and the SIL agreement.",
        epilog="Faults (--inject, comma-separated): drop=P (frames lost), crc=P, repeat=P, "
        "skip=P (alive counter), unknown=P (foreign ID), length=P (short frame), "
        "delay=N:MS (the ECU holds every N-th command MS ms), kill=K (ECU killed at step K "
        "and restarted), seed=S. Where the kernel has no CAN, --uml auto runs it all inside "
        "user-mode Linux (apt-get install user-mode-linux kmod).",
    )
    parser.add_argument(
        "--policy", required=True, help="exported policy or policies, comma-separated (dp1,adp)"
    )
    parser.add_argument(
        "--cycle", required=True, help="built-in cycle(s), comma-separated (hwfet,us06,wltc3b)"
    )
    parser.add_argument("--channel", help="SocketCAN interface (default: [hil] channel, vcan0)")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="fixed control period [hil] realtime_period_s (default: lock-step, as fast as "
        "the bus allows)",
    )
    parser.add_argument("--inject", metavar="FAULTS", help="fault injection (see below)")
    parser.add_argument("--protocol", default="paper", choices=["paper", "trip"])
    parser.add_argument(
        "--generated", default="generated", metavar="DIR", help="the export (default: %(default)s)"
    )
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="write each run's frame log (.asc/.blf), trajectory CSV and JSON result here",
    )
    parser.add_argument(
        "--uml",
        default="auto",
        choices=["auto", "always", "never"],
        help="run inside user-mode Linux: auto = only where the kernel has no SocketCAN",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from ..hil.batch import HilBatch, run_hil_batch  # deferred: python-can, cantools

    config = load_config(args.config)
    if args.channel:  # checked like the config key
        config_from_mapping({"hil": {"channel": args.channel}}, source="--channel")
        config = replace(config, hil=replace(config.hil, channel=args.channel))
    batch = HilBatch(
        policies=tuple(split_names(args.policy)),
        cycles=tuple(split_names(args.cycle)),
        generated=Path(args.generated),
        protocol=args.protocol,
        realtime=args.realtime,
        faults=args.inject,
        out_dir=Path(args.out) if args.out else None,
        uml=args.uml,
    )
    several = len(batch.policies) * len(batch.cycles) > 1
    if not args.json and _runs_in_uml(args.uml):
        print(
            f"ecoacc hil: no SocketCAN in this kernel; running in user-mode Linux "
            f"({config.hil.channel})",
            file=sys.stderr,
        )
    show = None if args.json else (_print_line if several else _print_row)
    rows = run_hil_batch(config, batch, on_row=show)
    if args.json:
        print(json.dumps(rows[0] if len(rows) == 1 else rows, indent=2))
    return 0


def _runs_in_uml(mode: str) -> bool:
    try:
        return want_uml(mode)
    except EcoAccError:
        return False  # run_hil_batch reports it


def _print_line(row: dict) -> None:
    """One line per run where a command runs several."""
    agreement = row["sil_agreement"]

    def fmt(key: str, spec: str) -> str:
        return "-" if row.get(key) is None else format(row[key], spec)

    print(
        f"hil {row['policy']} {row['cycle']}: {fmt('km_per_kWh', '.4f')} km/kWh "
        f"({fmt('ratio_vs_front_pct', '.1f')} %), {row['collisions']} collisions, "
        f"{fmt('steps_per_second', '.0f')} steps/s, latency p99 {fmt('latency_p99_ms', '.2f')} "
        f"ms, SIL {agreement['identical_steps']}/{agreement['steps_compared']} identical",
        flush=True,
    )


def _print_row(row: dict) -> None:
    print(text_table([row], EVALUATION_COLUMNS + HIL_COLUMNS))
    agreement = row["sil_agreement"]
    print(
        f"SIL agreement: {agreement['identical_steps']}/{agreement['steps_compared']} "
        f"identical commands, largest difference {agreement['max_command_difference_N']} N, "
        f"km/kWh {agreement['km_per_kWh_difference_pct']:+.4f} %"
    )
    print(f"dropped: {row['dropped']}; injected: {row['injected']}")
