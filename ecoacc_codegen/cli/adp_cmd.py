"""``ecoacc adp train``: fit the value network to a DP table and export it as ONNX."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..config import load_config
from ..cycles import load_cycle, select_training_cycles
from ..dp.grid import interp_trilinear
from ..dp.moves import INFEASIBLE_THRESHOLD_J
from ..model import build_models
from ..simulation.simulator import simulate
from .common import (
    add_artifacts_argument,
    add_cycles_argument,
    add_executor_arguments,
    add_out_argument,
    executor_options,
    split_names,
)
from .dp_cmd import add_training_arguments, config_with_training


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "adp",
        help="approximate DP: the value network",
        description="Approximate dynamic programming (paper section V-B).",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    train = actions.add_parser(
        "train",
        parents=[common],
        help="fit the value network, export and validate ONNX",
        description="Fit the [adp] MLP to a DP-Backward table (masked value head, "
        "feasibility classifier head), export it as ONNX with the normalisation folded in, "
        "check it with onnx.checker and validate it against torch with onnxruntime. The "
        "table is the [dp] table with the speed step divided by [adp] "
        "table_speed_refinement (default 1: the DP controllers' table), solved into "
        "--artifacts if missing. One network per training set (--leave-one-out, "
        "--per-cycle: one per cycle), each a task (--executor ray: side by side); a network "
        "already shipped or in --out is not trained again.",
    )
    train.add_argument(
        "--table",
        metavar="FILE.npz",
        help="fit to this DP table, here (default: the config's table(s), solved if missing)",
    )
    add_out_argument(train, str(Path("artifacts") / "adp"))
    add_artifacts_argument(train)
    add_training_arguments(train)
    add_executor_arguments(train)
    train.set_defaults(handler=_train)
    check = actions.add_parser(
        "check-optimizer",
        parents=[common],
        help="bounded look-ahead search vs the CasADi/IPOPT reference, whole cycles",
        description="Run ADP-Forward on each cycle with the bounded coarse-to-fine search and "
        "with IPOPT polishing every step (the reference NLP), and compare the energies.",
    )
    add_cycles_argument(check)
    check.add_argument("--protocol", default="paper", choices=["paper", "trip"])
    check.add_argument(
        "--solve-table",
        action="store_true",
        help="solve the network's DP table if missing, for the network's error along the "
        "trajectories (the default table: about 1-2 minutes on 2 cores; without it that "
        "line is left out)",
    )
    add_artifacts_argument(check)
    check.set_defaults(handler=_check)


def _train(args: argparse.Namespace) -> int:
    # deferred: torch, onnxruntime (adp) and numba (dp) load only for the command that runs
    from ..adp.artifact import train_adp_model
    from ..dp.table import load_value_table
    from ..sweep import ADP, DP, adp_tasks, run_phases, table_tasks

    config = config_with_training(args)
    if args.table:
        path, summary = train_adp_model(load_value_table(args.table), config, args.out)
        _print_adp(path, summary)
        return 0
    train = config.dp.train_cycles
    for name in train:
        load_cycle(name)
    mode = config.dp.training
    sets = [select_training_cycles(train, mode, c) for c in train] if mode != "all" else [train]
    where = {DP: Path(args.artifacts) / "dp", ADP: Path(args.out)}
    missing = [t.args[1] for t in adp_tasks(config, sets, where)]
    if len(missing) < len(sets):
        print(
            f"{len(sets) - len(missing)} of {len(sets)} networks shipped or in {args.out}: reused"
        )
    tasks = []

    def networks() -> list:  # listed once the tables are written: they travel with them
        tasks.extend(adp_tasks(config, missing, where))
        return tasks

    phases = [lambda: table_tasks([(config, s) for s in missing], where[DP]), networks]
    outcome = run_phases(phases, where, executor_options(args), not args.quiet, "adp train")
    for task in tasks:
        if task.key in outcome.outputs:
            print(f"trained on {', '.join(task.args[1])}:")
            _print_adp(Path(args.out) / f"{task.key}.onnx", outcome.value(task.key))
    outcome.raise_failures()
    return 0


def _print_adp(path: Path, summary: dict) -> None:
    report, check = summary["training"], summary["onnx_validation"]
    print(
        f"value network {summary['metadata']['architecture']}, {report['epochs']} epochs "
        f"in {report['seconds']:.0f} s on {report['train_points']} grid points"
    )
    print(
        f"  held out ({report['holdout_points']} points): RRMSE "
        f"{report['holdout_rrmse']:.4f} (paper 0.0955), RMSE {report['holdout_rmse_J']:.0f} J, "
        f"feasibility accuracy {report['holdout_feasibility_accuracy']:.4f}"
    )
    print(
        f"  onnxruntime vs torch on {check['points']} states: max abs "
        f"{check['max_abs_error_value_J']:.3g} J, max rel {check['max_rel_error_value']:.2e}"
    )
    print(f"wrote {path}, {path.with_suffix('.json').name}, {path.stem}_loss.png")


def _check(args: argparse.Namespace) -> int:
    # deferred: torch, onnxruntime (adp) and numba (dp) load only for the command that runs
    from ..adp.artifact import adp_value_table, ensure_adp_model, find_adp_value_table
    from ..adp.controller import AdpForwardPolicy
    from ..adp.nlp import NlpAdpPolicy
    from ..dp.table import training_cycles

    config = load_config(args.config)
    models = build_models(config)
    artifacts = Path(args.artifacts)
    train = training_cycles(config)
    value_fn = ensure_adp_model(config, models, train, artifacts)
    if args.solve_table:
        table = adp_value_table(config, models, train, artifacts / "dp")
    else:
        table = find_adp_value_table(config, models, train, artifacts / "dp")
    for name in split_names(args.cycle):
        cycle = load_cycle(name)
        runs = {}
        for policy in (
            AdpForwardPolicy(value_fn, models, config),
            NlpAdpPolicy(value_fn, models, config),
        ):
            start = time.perf_counter()
            run = simulate(policy, cycle, models, config, args.protocol)
            runs[policy.name] = (run, time.perf_counter() - start, policy)
        bounded, nlp = runs["adp"][0].metrics, runs["adp-nlp"][0].metrics
        gaps = runs["adp-nlp"][2].objective_gaps
        diff = 100.0 * (bounded["model_energy_kWh"] / nlp["model_energy_kWh"] - 1.0)
        print(
            f"{name}: bounded {bounded['model_energy_kWh']:.5f} kWh (model), "
            f"{bounded['energy_kWh']:.5f} kWh (plant); NLP {nlp['model_energy_kWh']:.5f} / "
            f"{nlp['energy_kWh']:.5f} kWh; bounded - NLP = {diff:+.3f} % (model energy)"
        )
        steps = len(runs["adp"][0].trajectory["motor_force_N"])
        if table is not None:
            print("  " + trajectory_error(table, value_fn, runs["adp"][0].trajectory))
        else:
            print("  network vs table along the trajectory: table not solved (--solve-table)")
        print(
            f"  IPOPT improved {len(gaps)} of {steps} steps' look-ahead objective, mean "
            f"{np.mean(gaps) if gaps else 0.0:.1f} J, max {max(gaps, default=0.0):.1f} J; "
            f"time per step: bounded {1e3 * runs['adp'][1] / steps:.1f} ms, with IPOPT "
            f"{1e3 * runs['adp-nlp'][1] / steps:.1f} ms"
        )
    return 0


def trajectory_error(table, value_fn, trajectory: dict) -> str:
    """The network against the table (trilinear) at the states a closed-loop run visited."""
    gap, speed, front = (trajectory[k] for k in ("gap_m", "speed_mps", "front_speed_mps"))
    inside = (gap > 0) & (gap <= table.gap.max)
    truth = interp_trilinear(table.value_J, table.axes, gap[inside], speed[inside], front[inside])
    net, _ = value_fn(gap[inside], speed[inside], front[inside])
    ok = truth < INFEASIBLE_THRESHOLD_J * 0.04
    err = net[ok] - truth[ok]
    rmse = float(np.sqrt(np.mean(err**2)))
    rrmse = rmse / float(np.sqrt(np.mean(truth[ok] ** 2)))
    return (
        f"network vs table along the trajectory ({ok.sum()} states): RMSE {rmse:.0f} J, "
        f"RRMSE {rrmse:.4f}, max |error| {np.max(np.abs(err)):.0f} J"
    )
