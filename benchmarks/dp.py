"""DP-Backward solve: wall time, sweeps, Bellman residual, state-action evaluations per second.

    .venv/bin/python benchmarks/dp.py [--tables default,fine] [--solvers sweeps,accelerated:20]
                                      [--config FILE | builtin:NAME] [--json FILE]
                                      [--cli-runs N]

Solves the value table of the default config (``--tables default``) and, with ``fine``, the
same problem on a 0.5 m/s speed grid, each from zero with the engine
(``ecoacc_codegen.dp.engine.value_iteration``, numba, compiled before the clock starts) and
each solver of ``--solvers`` (``[dp] solver`` values, each with its ``evaluation_sweeps``
after a colon, the config's 100 without; the first is the baseline), and prints wall time, greedy
improvements, sweeps, the final Bellman residual, the state-action evaluations per second,
and for every other solver its speed-up over the baseline and its values' largest
difference from the baseline's. In the same run it solves a small grid (``--small``,
gap step x speed step) twice: with the engine, and with the plain numpy reference
(``ecoacc_codegen.dp.reference``: textbook value iteration, the expectation inside the
backup) to the same, tighter tolerance (``--small-tolerance``), and prints both values'
maximum absolute and relative difference over the feasible states and the engine's
speed-up over the reference. With ``--cli-runs N`` it instead times N cold runs of
``ecoacc dp solve -q`` per solver (each a new process writing into a new folder, as a user
runs it: start-up, chain, solve, writing the table) and prints their wall times, the median
and each solver's median over the first's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecoacc_codegen.config import DP_SOLVERS, Config, load_config  # noqa: E402
from ecoacc_codegen.dp.accelerate import solve_absorbing_slice  # noqa: E402
from ecoacc_codegen.dp.engine import (  # noqa: E402
    CarFollowingGrid,
    chain_arguments,
)
from ecoacc_codegen.dp.markov import FrontSpeedChain  # noqa: E402
from ecoacc_codegen.dp.moves import INFEASIBLE_THRESHOLD_J  # noqa: E402
from ecoacc_codegen.dp.reference import reference_value_iteration  # noqa: E402
from ecoacc_codegen.dp.table import (  # noqa: E402
    solve_stationary,
    table_grid,
    training_chain,
    training_cycles,
)
from ecoacc_codegen.model import build_models  # noqa: E402

TABLES = {"default": {}, "fine": {"speed_step_mps": 0.5}}


def problem(config: Config) -> tuple[CarFollowingGrid, FrontSpeedChain]:
    """The DP's grid and front-speed chain for ``config`` (as ``ecoacc dp solve`` builds them)."""
    grid = table_grid(config, build_models(config))
    return grid, training_chain(config, training_cycles(config))


def engine_solve(config: Config, progress: bool = False) -> dict:
    grid, chain = problem(config)
    start = time.perf_counter()
    solution = solve_stationary(grid, chain, config.dp, progress)
    wall = time.perf_counter() - start
    return {
        "shape": list(solution.value_J.shape),
        "wall_s": wall,
        "improvements": solution.iterations,
        "sweeps": solution.sweeps,
        "residual_J": solution.residual_J,
        "converged": solution.converged,
        "evaluations_per_s": solution.state_action_evaluations / wall,
        "front_speed_corrections": solution.front_speed_corrections,
        "creep_sweeps": solution.creep_sweeps,
        "value_J": solution.value_J,
    }


def compile_slice_solver(config: Config) -> None:
    """Compile (or load) the accelerated solver's slice kernels, on a small problem."""
    grid, chain = problem(config)
    args = {**grid.kernel_arguments(), **chain_arguments(chain, grid.dt_s), "discount": 0.9}
    solve_absorbing_slice(args, 0.0, (grid.gap.n, grid.speed.n))


def difference(a: np.ndarray, b: np.ndarray) -> dict:
    """Largest absolute and relative difference of two tables over the states feasible in
    both, and whether their feasible sets are the same."""
    feasible = (a < INFEASIBLE_THRESHOLD_J) & (b < INFEASIBLE_THRESHOLD_J)
    if not feasible.any():
        raise SystemExit("no state is feasible in both tables: choose a finer --small grid")
    diff = np.abs(a - b)[feasible]
    return {
        "same_feasible_set": bool(
            np.array_equal(a < INFEASIBLE_THRESHOLD_J, b < INFEASIBLE_THRESHOLD_J)
        ),
        "max_abs_diff_J": float(diff.max()),
        "max_rel_diff": float((diff / np.maximum(np.abs(b[feasible]), 1.0)).max()),
    }


def compare_small(config: Config) -> dict:
    """The engine against the numpy reference on one small grid, same tolerance."""
    grid, chain = problem(config)
    dp = config.dp
    engine = engine_solve(config)
    reference = reference_value_iteration(grid, chain, dp.discount, dp.tolerance_J)
    n_moves = grid.moves.cost_J.shape[1]
    return {
        "shape": engine["shape"],
        "engine_wall_s": engine["wall_s"],
        "engine_sweeps": engine["sweeps"],
        "reference_wall_s": reference.seconds,
        "reference_sweeps": reference.sweeps,
        "reference_evaluations_per_s": reference.sweeps
        * reference.value_J.size
        * n_moves
        / reference.seconds,
        **difference(engine["value_J"], reference.value_J),
        "bound_J": 2 * dp.tolerance_J * dp.discount / (1.0 - dp.discount),
        "speedup": reference.seconds / engine["wall_s"],
    }


def cli_runs(solvers: list[str], runs: int, config_path: str | None) -> dict:
    """Wall time of ``runs`` cold ``ecoacc dp solve`` runs per solver label."""
    figures: dict[str, dict] = {}
    if config_path and not config_path.startswith("builtin:"):
        config_path = str(Path(config_path).resolve())  # read from the temp folder
    base = f'base = "{config_path}"\n' if config_path else ""
    with tempfile.TemporaryDirectory() as folder:
        for label in solvers:
            solver, _, evaluation = label.partition(":")
            toml = Path(folder) / f"{solver}-{evaluation or 'config'}.toml"
            sweeps = f"evaluation_sweeps = {evaluation}\n" if evaluation else ""
            toml.write_text(f'{base}[dp]\nsolver = "{solver}"\n{sweeps}')
            walls = []
            for run in range(runs):
                out = Path(folder) / f"{toml.stem}-{run}"
                command = [sys.executable, "-m", "ecoacc_codegen", "dp", "solve", "-q"]
                start = time.perf_counter()
                subprocess.run([*command, "--config", str(toml), "--out", str(out)], check=True)
                walls.append(time.perf_counter() - start)
            median = statistics.median(walls)
            first = figures[solvers[0]]["median_s"] if figures else median
            figures[label] = {"wall_s": walls, "median_s": median, "vs_first": median / first}
            print(
                f"ecoacc dp solve, {label:14s}: {', '.join(f'{w:.1f}' for w in walls)} s; median "
                f"{median:.2f} s ({median / first:.2f}x the {solvers[0]} solver's)",
                flush=True,
            )
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tables", default="default", help="default, fine, or both: default,fine")
    parser.add_argument(
        "--small",
        default="80x4",
        help="the reference comparison's grid, GAPxSPEED steps in m and m/s (default 80x4)",
    )
    parser.add_argument(
        "--small-tolerance",
        type=float,
        default=1.0,
        help="Bellman residual both solvers of the small grid stop at, J (default 1)",
    )
    parser.add_argument(
        "--solvers",
        default="sweeps,accelerated:20",
        help="[dp] solver values to time, each optionally with its evaluation_sweeps after a "
        "colon; the first is the baseline (default sweeps,accelerated:20)",
    )
    parser.add_argument(
        "--config", help="TOML config or builtin:NAME (default: the built-in defaults)"
    )
    parser.add_argument("--json", type=Path, help="also write the figures as JSON")
    parser.add_argument(
        "--cli-runs",
        type=int,
        metavar="N",
        help="time N cold runs of 'ecoacc dp solve' per solver instead (the median is the figure)",
    )
    args = parser.parse_args()
    names = [t.strip() for t in args.tables.split(",") if t.strip()]
    unknown = sorted(set(names) - set(TABLES))
    if unknown:
        parser.error(f"unknown table(s) {', '.join(unknown)}; known: {', '.join(TABLES)}")
    solvers = [t.strip() for t in args.solvers.split(",") if t.strip()]
    bad = sorted({t.split(":")[0] for t in solvers} - set(DP_SOLVERS))
    if bad or not solvers:
        parser.error(f"unknown solver(s) {', '.join(bad)}; known: {', '.join(DP_SOLVERS)}")
    gap_step, speed_step = (float(x) for x in args.small.split("x"))
    if args.cli_runs:
        figures = cli_runs(solvers, args.cli_runs, args.config)
        if args.json:
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
        return 0

    base = load_config(args.config)
    tiny = dataclasses.replace(base.dp, gap_step_m=200.0, speed_step_mps=8.0)
    engine_solve(base.replace(dp=tiny))  # numba compiles (or loads its cache) off the clock
    compile_slice_solver(base.replace(dp=tiny))
    small = dataclasses.replace(base.dp, gap_step_m=100.0, speed_step_mps=4.0, tolerance_J=1.0)
    engine_solve(base.replace(dp=dataclasses.replace(small, solver="accelerated")))  # its kernels
    figures: dict[str, dict] = {}
    for name in names:
        baseline = None
        for label in solvers:
            solver, _, evaluation = label.partition(":")
            sweeps = {"evaluation_sweeps": int(evaluation)} if evaluation else {}
            dp = dataclasses.replace(base.dp, **TABLES[name], **sweeps, solver=solver)
            config = base.replace(dp=dp)
            result = engine_solve(config, progress=True)
            values = result.pop("value_J")
            line = (
                f"{name:8s} {'x'.join(map(str, result['shape']))} {label:14s}: "
                f"{result['wall_s']:.1f} s, {result['improvements']} improvements, "
                f"{result['sweeps']} sweeps, residual {result['residual_J']:.3g} J (tolerance "
                f"{config.dp.tolerance_J:g} J), "
                f"{result['evaluations_per_s'] / 1e6:.1f} M state-action evaluations/s"
            )
            if baseline is None:
                baseline = (result, values)
            else:
                result["speedup"] = baseline[0]["wall_s"] / result["wall_s"]
                result["vs_baseline"] = difference(values, baseline[1])
                vs = result["vs_baseline"]
                line += (
                    f"; {result['speedup']:.2f}x the {solvers[0]} solver, values within "
                    f"{vs['max_abs_diff_J']:.3g} J (relative {vs['max_rel_diff']:.2e}) of its, "
                    f"same feasible set: {vs['same_feasible_set']}"
                )
            figures[f"{name}/{label}"] = result
            print(line, flush=True)
    small_dp = dataclasses.replace(
        base.dp, gap_step_m=gap_step, speed_step_mps=speed_step, tolerance_J=args.small_tolerance
    )
    small = base.replace(dp=small_dp)
    result = compare_small(small)
    figures["small_vs_reference"] = result
    print(
        f"small    {'x'.join(map(str, result['shape']))}: engine {result['engine_wall_s']:.2f} s "
        f"({result['engine_sweeps']} sweeps), numpy reference {result['reference_wall_s']:.1f} s "
        f"({result['reference_sweeps']} sweeps, "
        f"{result['reference_evaluations_per_s'] / 1e6:.2f} M evaluations/s): speed-up "
        f"{result['speedup']:.0f}x; values: max |diff| {result['max_abs_diff_J']:.3g} J, "
        f"relative {result['max_rel_diff']:.2e} (bound 2 tol gamma/(1-gamma) = "
        f"{result['bound_J']:.3g} J), same feasible set: {result['same_feasible_set']}"
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
