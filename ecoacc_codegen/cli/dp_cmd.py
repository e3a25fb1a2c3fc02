"""``ecoacc dp solve``: compute the DP-Backward value table and write it as an artefact."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from ..config import Config, load_config
from ..cycles import load_cycle, select_training_cycles
from ..errors import EcoAccError
from ..fileio import write_json_atomic, write_text_atomic
from ..model import build_models
from ..tables import Column, markdown_table, text_table
from .common import (
    add_artifacts_argument,
    add_cycles_argument,
    add_executor_arguments,
    add_out_argument,
    executor_options,
    split_names,
)

DEFAULT_DP_DIR = Path("artifacts") / "dp"


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "dp",
        help="dynamic programming: the DP-Backward value table",
        description="Dynamic programming (paper section V-A).",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    solve = actions.add_parser(
        "solve",
        parents=[common],
        help="solve V(d, v, v_f) and write it (.npz + .json)",
        description="Value iteration (discounted, modified policy iteration) on the grid of "
        "[dp] with the front-speed Markov chain fitted to the training cycles. Writes "
        "value_table-<cycles>-<hash>.npz and .json; evaluate reuses a table with the same "
        "inputs hash, and a table --out already holds is not solved again. With "
        "--leave-one-out the tables are independent tasks (--executor ray: side by side).",
    )
    add_out_argument(solve, str(DEFAULT_DP_DIR))
    add_training_arguments(solve)
    add_executor_arguments(solve)
    solve.set_defaults(handler=_solve)
    refine = actions.add_parser(
        "refine",
        parents=[common],
        help="grid refinement study: closed loop vs grid",
        description="Solve the table on several grids (GAPxSPEED steps, e.g. 20x2) and run "
        "DP-I and DP-II on the cycles (paper protocol): how the closed-loop result changes as "
        "the grid is refined. Writes refinement.md and refinement.json to --out. Each grid's "
        "table, then each (grid, cycle)'s runs, is a task (--executor ray: side by side).",
    )
    refine.add_argument(
        "--grids",
        default="20x2,10x1,5x1,10x0.5",
        metavar="LIST",
        help="comma-separated gap_step_m x speed_step_mps (default: %(default)s)",
    )
    add_cycles_argument(refine)
    add_out_argument(refine, "results")
    add_artifacts_argument(refine)
    add_executor_arguments(refine)
    refine.set_defaults(handler=_refine)
    risk = actions.add_parser(
        "risk",
        parents=[common],
        help="how much of the table is the infeasible cost",
        description="The discounted probability, under the table's own greedy policy, of "
        "ever leaving the feasible set (collision, gap beyond the limit), from every state, "
        "and the share of the value it makes up (1e9 J times that probability): a table "
        "whose values are mostly that share steers its controllers by risk, not energy. "
        "Finds (or solves) the config's table.",
    )
    add_artifacts_argument(risk)
    risk.add_argument("--json", action="store_true", help="print the summary as JSON")
    risk.set_defaults(handler=_risk)


def add_training_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--train-cycles",
        metavar="NAMES",
        help="comma-separated cycles for the front-speed chain "
        "(default: dp.train_cycles, all three built-ins)",
    )
    parser.add_argument(
        "--leave-one-out",
        action="store_true",
        help="train without the evaluated cycle: DP tables ([dp] training; dp solve: one "
        "table per cycle left out) and RL models ([rl] training)",
    )
    parser.add_argument(
        "--per-cycle",
        action="store_true",
        help="train on the evaluated cycle alone (the paper's one agent per scenario): DP "
        "tables and RL models",
    )


def config_with_training(args: argparse.Namespace) -> Config:
    """The config with the command line's training choices applied."""
    config = load_config(args.config)
    dp = config.dp
    if args.train_cycles:
        names = tuple(split_names(args.train_cycles))
        dp = dataclasses.replace(dp, train_cycles=names)
    if args.leave_one_out and args.per_cycle:
        raise EcoAccError("--leave-one-out and --per-cycle exclude each other")
    mode = "leave-one-out" if args.leave_one_out else "per-cycle" if args.per_cycle else None
    if mode is not None:
        dp = dataclasses.replace(dp, training=mode)
        config = config.replace(rl=dataclasses.replace(config.rl, training=mode))
    return config.replace(dp=dp)


def _solve(args: argparse.Namespace) -> int:
    # deferred: numba (dp), torch and SB3 (the sweep's tasks), loaded only for the command
    from ..executor import run_tasks
    from ..sweep import table_key, table_tasks

    config = config_with_training(args)
    options = executor_options(args)
    for name in config.dp.train_cycles:
        load_cycle(name)  # a bad name fails before minutes of work
    models = build_models(config)
    train = list(config.dp.train_cycles)
    mode = config.dp.training
    sets = (
        [select_training_cycles(train, mode, name) for name in train]
        if mode != "all"
        else [tuple(train)]
    )
    out = Path(args.out)
    tasks = table_tasks([(config, cycles) for cycles in sets], out, sub="")
    for cycles in sets:
        stem = table_key(config, models, cycles)
        if all(t.key != stem for t in tasks):
            print(f"{out / stem}.npz: already solved (same inputs hash), reused")
    for task in tasks:
        print(f"solving the value table, front-speed chain trained on {', '.join(task.args[1])}")
    outcome = run_tasks(tasks, out, options, progress=not args.quiet, desc="dp solve")
    for task in tasks:
        if task.key in outcome.outputs:
            print(f"trained on {', '.join(task.args[1])}:")
            print(describe_table(outcome.value(task.key)))
            print(f"wrote {out / task.key}.npz and .json")
    outcome.raise_failures()
    return 0


def describe_table(meta: dict) -> str:
    """Summary lines of a table's metadata."""
    conv = meta["convergence"]
    axes = meta["axes"]
    grid = " x ".join(f"{name} {a['n']} (step {a['step']:g})" for name, a in axes.items())
    solver = meta.get("solver", "sweeps")
    lines = [
        f"  grid: {grid}; {meta['feasible_states']} of {meta['states']} states feasible",
        f"  {meta['formulation']}, solver {solver}, discount {meta['discount']}",
        f"  iterations {conv['iterations']} ({conv['sweeps']} sweeps), Bellman residual "
        f"{conv['residual_J']:.3g} J (tolerance {conv['tolerance_J']:g}), "
        f"{'converged' if conv['converged'] else 'NOT converged'}",
    ]
    if solver == "accelerated":
        exact = ", ".join(f"{v:g}" for v in conv.get("exact_front_speeds_mps", [])) or "none"
        lines.append(
            f"  front speeds solved exactly (m/s): {exact}; "
            f"{conv.get('front_speed_corrections', 0)} corrections, "
            f"{conv.get('creep_sweeps', 0)} creep sweeps"
        )
    lines.append(
        f"  {conv['seconds']:.1f} s, {conv['evaluations_per_second'] / 1e6:.1f} million "
        "state-action evaluations per second"
    )
    return "\n".join(lines)


def _parse_grids(text: str) -> list[tuple[float, float]]:
    grids = []
    for item in split_names(text):
        try:
            gap, speed = (float(x) for x in item.lower().split("x"))
        except ValueError:
            raise EcoAccError(f"--grids: '{item}' is not GAPxSPEED (e.g. 10x1)") from None
        if gap <= 0 or speed <= 0:
            raise EcoAccError(f"--grids: '{item}': steps must be > 0")
        grids.append((gap, speed))
    return grids


def _refine(args: argparse.Namespace) -> int:
    # deferred: numba (dp), torch and SB3 (the sweep's tasks), loaded only for the command
    from ..sweep import EvalJob, evaluate_jobs

    base = load_config(args.config)
    grids = _parse_grids(args.grids)
    cycles = split_names(args.cycle)
    for name in cycles:
        load_cycle(name)
    jobs, names = [], {}
    for gap_step, speed_step in grids:
        config = base.replace(
            dp=dataclasses.replace(base.dp, gap_step_m=gap_step, speed_step_mps=speed_step)
        )
        grid = f"{gap_step:g} m x {speed_step:g} m/s"
        for cycle in cycles:
            key = f"{gap_step:g}x{speed_step:g}:{cycle}"
            names[key] = grid
            job = EvalJob(key, config, ("dp1", "dp2"), load_cycle(cycle), "paper", False)
            jobs.append(job)
    print(f"{len(grids)} grids x {len(cycles)} cycles: {', '.join(sorted(set(names.values())))}")
    evaluations, outcome = evaluate_jobs(
        jobs, args.artifacts, executor_options(args), progress=not args.quiet
    )
    rows = [
        {"grid": names[key], **row} for key, result in evaluations.items() for row in result.rows
    ]
    columns = (
        Column("grid", "grid"),
        Column("policy", "policy"),
        Column("cycle", "cycle"),
        Column("distance_m", "distance [m]", ".1f"),
        Column("km_per_kWh", "km/kWh", ".4f"),
        Column("ratio_vs_front_pct", "ratio [%]", ".1f"),
        Column("min_gap_m", "min gap [m]", ".1f"),
    )
    out = Path(args.out)
    write_json_atomic(out / "refinement.json", rows)
    write_text_atomic(
        out / "refinement.md",
        "# DP grid refinement (paper protocol)\n\n" + markdown_table(rows, columns) + "\n",
    )
    print(text_table(rows, columns))
    print(f"wrote {out / 'refinement.md'} and refinement.json")
    outcome.raise_failures()
    return 0


def _risk(args: argparse.Namespace) -> int:
    # deferred: numba (dp), loaded only for the command that runs
    from ..dp.diagnostics import infeasible_risk
    from ..dp.table import ensure_value_table, training_cycles

    config = load_config(args.config)
    models = build_models(config)
    table = ensure_value_table(config, models, training_cycles(config), Path(args.artifacts) / "dp")
    summary = infeasible_risk(table, models, config).summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(
        f"{summary['feasible_states']} feasible states, discounted probability of leaving the "
        f"feasible set: median {summary['probability_median']:.3g}, 90th percentile "
        f"{summary['probability_p90']:.3g}, largest {summary['probability_max']:.3g}; "
        f"median share of the value {summary['share_of_value_median']:.3g} "
        f"({summary['sweeps']} evaluation sweeps)"
    )
    return 0
