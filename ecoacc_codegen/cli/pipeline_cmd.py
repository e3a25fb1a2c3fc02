"""``ecoacc pipeline``: the main job on the shipped defaults, end to end (see ``pipeline.py``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..config import load_config
from ..cycles import load_cycle
from .common import (
    add_artifacts_argument,
    add_cycles_argument,
    add_executor_arguments,
    add_out_argument,
    executor_options,
    split_names,
)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "pipeline",
        parents=[common],
        help="the main job: fit, DP, evaluate, export, build, footprint, HiL, report",
        description="Run the whole pipeline on the config (default: shipped defaults): fit "
        "the motor model, solve or reuse the DP table, evaluate every policy with an artefact "
        "(front, idm, dp1, dp2, adp, dqn, ddpg, oracle) on every cycle under both protocols, "
        "export the C with ecoacc-export, build it, measure its footprint, run every exported "
        "policy over vcan0 (HiL), and write report.md to --out. Each stage is skipped when its "
        "inputs (config, toolkit sources, artefacts) have not changed since the last run. "
        "With --executor ray, --train's trainings and the evaluation's (cycle, protocol) runs "
        "are Ray tasks side by side.",
    )
    add_out_argument(parser, "results")
    add_cycles_argument(parser)
    parser.add_argument(
        "--generated",
        metavar="DIR",
        help="where ecoacc-export writes the C (default: generated for the default "
        "configuration, OUT/generated for --config FILE)",
    )
    parser.add_argument(
        "--train",
        action="store_true",
        help="train the ADP/DQN/DDPG artefacts that are missing for the config (default: "
        "use the shipped or cached ones and leave out a policy that has none)",
    )
    parser.add_argument("--no-hil", action="store_true", help="leave out the HiL runs")
    parser.add_argument(
        "--no-footprint", action="store_true", help="leave out the footprint measurement"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="redo every stage even if its inputs are unchanged, and replace the export "
        "folder even if it holds another configuration's export (refused without it)",
    )
    add_artifacts_argument(parser)
    add_executor_arguments(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    # deferred: the pipeline loads every stage (numba, onnx, python-can), only when it runs
    from ..pipeline import PipelineOptions, run_pipeline

    cycles = split_names(args.cycle)
    for name in cycles:
        load_cycle(name)  # a bad name fails now, not after the DP solve
    options = PipelineOptions(
        out=Path(args.out),
        cycles=cycles,
        artifacts=Path(args.artifacts),
        generated=Path(args.generated) if args.generated else None,
        train=args.train,
        hil=not args.no_hil,
        footprint=not args.no_footprint,
        force=args.force,
        executor=executor_options(args),
    )
    return run_pipeline(load_config(args.config), options)
