"""``ecoacc evaluate``: closed-loop runs of policies on drive cycles."""

from __future__ import annotations

import argparse
import json

from ..cycles import EVALUATION_CYCLES, load_cycle
from ..policies import check_policy_names, policy_descriptions
from ..simulation.simulator import EvalProtocol
from ..tables import EVALUATION_COLUMNS, text_table
from .common import add_artifacts_argument, add_executor_arguments, executor_options, split_names
from .dp_cmd import add_training_arguments, config_with_training


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    policies = "; ".join(f"{k}: {v}" for k, v in policy_descriptions().items())
    parser = sub.add_parser(
        "evaluate",
        parents=[common],
        help="run policies on drive cycles, print the figures",
        description="Closed-loop simulation: the host starts d(0) behind the front vehicle at "
        "v(0) and follows it under the chosen policy. Prints distance, plant and "
        f"controller-model energy, km/kWh, the ratio to the front vehicle and safety figures. "
        "Each (cycle, protocol) is a task, after the tasks that solve or train the missing "
        f"artefacts (--executor ray: side by side). Policies: {policies}.",
    )
    parser.add_argument(
        "--policy",
        default="front,idm",
        metavar="NAMES",
        help="comma-separated policies (default: %(default)s)",
    )
    parser.add_argument(
        "--cycle",
        default=",".join(EVALUATION_CYCLES),
        metavar="NAMES",
        help="comma-separated built-in cycles or CSV files (time_s,speed_mps) "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--protocol",
        default="paper",
        choices=["paper", "trip", "both"],
        help="paper: ends with the cycle; trip: goes on until the host stops "
        "within 50 m of the parked front car (a cycle that ends in motion: the front car "
        "brakes to rest first, [simulation] trip_end_decel_mps2) (default: %(default)s)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print JSON (an object for one run, a list for several)"
    )
    parser.add_argument("--plot", metavar="FILE.png", help="plot speed, distance and gap")
    add_artifacts_argument(parser)
    parser.add_argument(
        "--no-oracle",
        action="store_true",
        help="skip the oracle DP run that gives oracle_gain_share",
    )
    add_training_arguments(parser)
    add_executor_arguments(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    # deferred: numba, torch, SB3 (the policies' packages), loaded only for the command
    from ..sweep import evaluate_sweep

    config = config_with_training(args)
    protocols = [p.value for p in EvalProtocol] if args.protocol == "both" else [args.protocol]
    policies, cycles = split_names(args.policy), split_names(args.cycle)
    check_policy_names(policies)
    for name in cycles:
        load_cycle(name)  # a bad name fails before any task starts
    result = evaluate_sweep(
        policies,
        cycles,
        protocols,
        config,
        args.artifacts,
        executor_options(args),
        progress=not args.json,
        with_oracle=not args.no_oracle,
    )
    if args.json:
        payload = result.rows[0] if len(result.rows) == 1 else result.rows
        print(json.dumps(payload, indent=2))
    else:
        print(text_table(result.rows, EVALUATION_COLUMNS))
        for note in result.notes:
            print(f"note: {note}")
    if args.plot:
        # deferred: matplotlib (plots), loaded only to draw: every command imports this module
        from ..plots import plot_runs

        path = plot_runs(result.runs, args.plot)
        if not args.json:
            print(f"wrote {path}")
    return 0
