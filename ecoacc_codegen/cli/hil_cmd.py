"""``ecoacc hil``: the Python plant on a CAN bus against the exported C as an ECU process, or
against an external controller on any python-can interface."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..config import config_from_mapping, load_config
from ..errors import EcoAccError
from ..scenarios.spec import shipped_scenarios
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
        help="run the plant shim on a CAN bus against the exported ECU or a real controller",
        description="Hardware-in-the-loop over CAN. --ecu process (the default) builds "
        "generated/ecu (the exported controller core plus Linux SocketCAN I/O), starts it, "
        "drives the plant shim (front vehicle from the cycle, host dynamics with the plant "
        "energy model at [hil] plant_substeps per control period) over the bus with the "
        "frames of hil/ecoacc.dbc (AUTOSAR E2E Profile 1), stops the ECU, runs the same C in "
        "the software loop and compares. --scenario runs scenario files (cut-ins, cut-outs, "
        "braking, dropouts sent as Valid = 0, noise, delays) as ecoacc scenario run does and "
        "compares with the exported C in the software loop. --ecu external starts no ECU: the "
        "shim is the plant in real time at [hil] realtime_period_s against whatever "
        "controller answers on the bus (any python-can interface: --interface pcan "
        "--channel PCAN_USBBUS1 --bitrate 500000), waiting at most [hil] external_wait_s for "
        "its first valid command. Prints the evaluate metrics (a scenario: the figures of "
        "ecoacc scenario run) plus frames, latency, deadline misses, drops per reason, time "
        "in fallback and the SIL agreement.",
        epilog="Faults (--inject, comma-separated): drop=P (frames lost), crc=P, repeat=P, "
        "skip=P (alive counter), unknown=P (foreign ID), length=P (short frame), "
        "delay=N:MS (the ECU holds every N-th command MS ms), kill=K (ECU killed at step K "
        "and restarted), seed=S; delay and kill need --ecu process. Where the kernel has no "
        "CAN, --uml auto runs socketcan on vcan0 inside user-mode Linux (apt-get install "
        "user-mode-linux kmod).",
    )
    parser.add_argument(
        "--policy",
        help="exported policy or policies, comma-separated (dp1,adp); with --ecu external "
        "the policy the controller on the bus runs (for the SIL comparison), or none",
    )
    parser.add_argument(
        "--cycle",
        metavar="NAMES",
        help="comma-separated built-in cycles (hwfet,us06,wltc3b) or CSV files "
        "(time_s,speed_mps); a file's runs are named after its stem (hil-dp1-my_cycle.json)",
    )
    parser.add_argument(
        "--scenario",
        metavar="FILES",
        help="comma-separated scenario files (TOML, docs/scenarios.md) or shipped scenarios "
        "by name (cut_in_mid_close,dropout_mid_cruise): the scenario's events, measurement "
        "and delays as in ecoacc scenario run, over the bus, compared with the exported C in "
        "the software loop",
    )
    parser.add_argument(
        "--scenario-suite",
        action="store_true",
        help="every shipped scenario (ecoacc scenario suite's files), as --scenario",
    )
    parser.add_argument(
        "--ecu",
        default="process",
        choices=["process", "external"],
        help="process: start the generated ECU program (SocketCAN); external: a controller "
        "already on the bus answers, the plant runs in real time (default: %(default)s)",
    )
    parser.add_argument(
        "--interface",
        help="python-can interface: socketcan, pcan, vector, kvaser, virtual, ... (default: "
        "[hil] interface, socketcan)",
    )
    parser.add_argument(
        "--channel",
        help="bus channel: vcan0, can0, PCAN_USBBUS1, ... (default: [hil] channel, vcan0)",
    )
    parser.add_argument(
        "--bitrate",
        type=int,
        help="bit rate in bit/s where the interface sets it (default: [hil] bitrate, 500000)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="fixed control period [hil] realtime_period_s (default: lock-step, as fast as "
        "the bus allows)",
    )
    parser.add_argument("--inject", metavar="FAULTS", help="fault injection (see below)")
    parser.add_argument(
        "--protocol",
        default="paper",
        choices=["paper", "trip"],
        help="paper: ends with the cycle; trip: goes on until the host stops behind the "
        "parked front car, as in ecoacc evaluate (default: %(default)s)",
    )
    parser.add_argument(
        "--generated",
        metavar="DIR",
        default="generated",
        help="the export (default: %(default)s, the default car's; ecoacc-export --config "
        "my_car.toml writes generated-my_car)",
    )
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="write each run's frame log ([hil] log_format: asc, blf or mf4), trajectory CSV "
        "and JSON result here",
    )
    parser.add_argument(
        "--uml",
        default="auto",
        choices=["auto", "always", "never"],
        help="run inside user-mode Linux: auto = only socketcan on a vcan channel where the "
        "kernel has no SocketCAN",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    # deferred: python-can (with asammdf), cantools
    from ..hil.batch import HilBatch, check_batch, run_hil_batch, runs_in_uml
    from ..hil.scenario import agreement_table

    config = load_config(args.config)
    given = {
        key: value
        for key, value in (
            ("interface", args.interface),
            ("channel", args.channel),
            ("bitrate", args.bitrate),
        )
        if value is not None
    }
    for key, value in given.items():  # checked like the config keys
        config_from_mapping({"hil": {key: value}}, source=f"--{key}")
    config = replace(config, hil=replace(config.hil, **given))
    if not args.policy and args.ecu == "process":
        raise EcoAccError("--policy is required (it names the ECU program's controller)")
    scenarios = split_names(args.scenario) if args.scenario else []
    if args.scenario_suite:
        scenarios += [str(p) for p in shipped_scenarios()]
    if not args.cycle and not scenarios:
        raise EcoAccError("give --cycle NAMES, --scenario FILES or --scenario-suite")
    batch = HilBatch(
        policies=tuple(split_names(args.policy)) if args.policy else (),
        cycles=tuple(split_names(args.cycle)) if args.cycle else (),
        scenarios=tuple(scenarios),
        generated=Path(args.generated),
        protocol=args.protocol,
        realtime=args.realtime,
        faults=args.inject,
        out_dir=Path(args.out) if args.out else None,
        uml=args.uml,
        ecu=args.ecu,
    )
    check_batch(batch, config)  # a bad cycle name or file fails before anything starts
    several = len(batch.run_policies()) * (len(batch.cycles) + len(batch.scenarios)) > 1
    if not args.json and _quietly(runs_in_uml, config, batch):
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
    scenario_rows = [row for row in rows if "scenario" in row]
    if scenario_rows:
        print(agreement_table(scenario_rows))
    return 0


def _quietly(check, *args) -> bool:
    try:
        return check(*args)
    except EcoAccError:
        return False  # run_hil_batch reports it


def _print_line(row: dict) -> None:
    """One line per run where a command runs several."""
    if "scenario" in row:
        _print_scenario_line(row)
        return
    agreement = row["sil_agreement"]
    sil = (
        f"SIL {agreement['identical_steps']}/{agreement['steps_compared']} identical"
        if agreement is not None
        else "no SIL run (policy not named)"
    )

    def fmt(key: str, spec: str) -> str:
        return "-" if row.get(key) is None else format(row[key], spec)

    print(
        f"hil {row['policy']} {row['cycle']}: {fmt('km_per_kWh', '.4f')} km/kWh "
        f"({fmt('ratio_vs_front_pct', '.1f')} %), {row['collisions']} collisions, "
        f"{fmt('steps_per_second', '.0f')} steps/s, latency p99 {fmt('latency_p99_ms', '.2f')} "
        f"ms, {sil}",
        flush=True,
    )


def _print_scenario_line(row: dict) -> None:
    """A scenario run: its collision and TTC (the table after all runs compares with SIL)."""
    ttc = "-" if row["min_ttc_s"] is None else f"{row['min_ttc_s']:.2f} s"
    hit = f"collision at {row['collision_time_s']:g} s" if row["collision"] else "no collision"
    print(
        f"hil {row['policy']} {row['scenario']}: {hit}, min TTC {ttc}, "
        f"{row['frames_tx']} frames out, {row['deadline_misses']} deadline misses",
        flush=True,
    )


def _print_row(row: dict) -> None:
    if "scenario" in row:
        _print_scenario_line(row)
        return
    print(text_table([row], EVALUATION_COLUMNS + HIL_COLUMNS))
    agreement = row["sil_agreement"]
    if agreement is None:
        print(f"SIL agreement: none ({row['sil_note']})")
    else:
        print(
            f"SIL agreement: {agreement['identical_steps']}/{agreement['steps_compared']} "
            f"identical commands, largest difference {agreement['max_command_difference_N']} "
            f"N, km/kWh {agreement['km_per_kWh_difference_pct']:+.4f} %"
        )
    print(f"dropped: {row['dropped']}; injected: {row['injected']}")
