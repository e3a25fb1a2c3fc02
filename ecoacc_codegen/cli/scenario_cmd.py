"""``ecoacc scenario``: cut-ins, cut-outs, braking, dropouts, noise, delays (docs/scenarios.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..config import load_config
from ..errors import EcoAccError
from ..scenarios.spec import shipped_scenarios
from ..scenarios.suite import (
    DEFAULT_POLICIES,
    SCENARIO_POLICIES,
    load_scenarios,
    markdown_table,
    run_suite,
    summary_lines,
    write_suite,
)
from .common import add_artifacts_argument, add_out_argument, split_names


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "scenario",
        help="run scenario files (cut-in, cut-out, braking, dropout, noise, delays)",
        description="Drive controllers through scenario files (TOML, docs/scenarios.md): the "
        "plant runs on the true gap, the controller sees the measured (noisy, delayed, "
        "possibly invalid) one. Prints collisions, whether the physics allowed avoiding them, "
        "the smallest TTC and time gap, the largest deceleration and the time without target.",
    )
    actions = parser.add_subparsers(dest="scenario_command", required=True, metavar="ACTION")
    run = actions.add_parser(
        "run", parents=[common], help="run one scenario file", description="Run one scenario."
    )
    run.add_argument(
        "file",
        metavar="FILE",
        help="the scenario file (TOML), or a shipped scenario by name (cut_in_mid_close)",
    )
    _add_common(run, default="idm")
    run.add_argument("--json", action="store_true", help="print every run's figures as JSON")
    run.set_defaults(handler=_run)
    suite = actions.add_parser(
        "suite",
        parents=[common],
        help="run the shipped scenarios (or --scenarios FILES) for every policy",
        description="Run the shipped scenario suite for every policy and print the table; "
        "--out writes scenarios.md and scenarios.json.",
    )
    _add_common(suite, default=None)
    suite.add_argument(
        "--scenarios",
        metavar="FILES",
        help="comma-separated scenario files (or shipped scenarios by name) instead of the "
        "shipped suite",
    )
    add_out_argument(suite, default="")
    suite.set_defaults(handler=_suite)


def _add_common(parser: argparse.ArgumentParser, default: str | None) -> None:
    parser.add_argument(
        "--policy",
        default=default,
        metavar="NAMES",
        help=f"comma-separated controllers of {', '.join(SCENARIO_POLICIES)} (default: "
        + (default or f"{', '.join(DEFAULT_POLICIES)}, the learned ones where their model loads")
        + ")",
    )
    parser.add_argument(
        "--c-export",
        metavar="DIR",
        help="also run the exported C step functions of this export folder (software in the "
        "loop) beside the Python controllers that have one",
    )
    add_artifacts_argument(parser)


def _outcome(args: argparse.Namespace, files: list[str], default_policies):
    config = load_config(args.config)
    scenarios = load_scenarios(files)
    names = split_names(args.policy) if args.policy else list(default_policies)
    c_export = Path(args.c_export) if args.c_export else None
    return run_suite(
        scenarios, names, config, Path(args.artifacts), c_export, skip_missing=not args.policy
    )


def _run(args: argparse.Namespace) -> int:
    outcome = _outcome(args, [args.file], ["idm"])
    if args.json:
        rows = [
            {"scenario": r.scenario, "policy": r.policy, "runner": r.runner, **r.metrics}
            for r in outcome.runs
        ]
        print(json.dumps(rows, indent=2))
        return 0
    print(markdown_table(outcome.runs))
    for line in summary_lines(outcome):
        print(line)
    return 0


def _suite(args: argparse.Namespace) -> int:
    files = split_names(args.scenarios) if args.scenarios else [str(p) for p in shipped_scenarios()]
    if not files:
        raise EcoAccError("no scenario files (the package ships none?)")
    outcome = _outcome(args, files, DEFAULT_POLICIES)
    print(markdown_table(outcome.runs))
    for line in summary_lines(outcome):
        print(line)
    if args.out:
        for path in write_suite(outcome, Path(args.out)).values():
            print(f"wrote {path}")
    return 0
