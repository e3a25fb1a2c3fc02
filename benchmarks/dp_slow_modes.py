"""Why the DP solve needs ~10,000 sweeps, and two accelerations that were tried (not adopted).

    .venv/bin/python benchmarks/dp_slow_modes.py [--grid 40x2]

On a small grid (gap step x speed step) of the default problem, with the engine's own sweep
kernel: (1) the solver as it is (modified policy iteration, ``[dp]`` tolerance) and a
reference converged to 0.01 J; (2) the one-sweep change of every state after an evaluation
block (how much of it is the median: the eigenvalue-1 modes only the discount damps) and the
front-speed chain's largest eigenvalues; (3) every state extrapolated along its last change
after each evaluation block, ``V + gamma / (1 - gamma) dV``; (4) a coarse correction on the
front-speed chain (each front speed's median change, solved through the chain) from a
residual of 1e5 J on. Prints improvements, sweeps, the distance to the reference where both
are feasible and how many states changed feasibility. docs/experiments.md (DP solve time)
has the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from dp import problem  # noqa: E402

from ecoacc_codegen.config import Config  # noqa: E402
from ecoacc_codegen.dp import kernels  # noqa: E402
from ecoacc_codegen.dp.engine import _gap_innermost, _residual, chain_arguments  # noqa: E402
from ecoacc_codegen.dp.moves import INFEASIBLE_THRESHOLD_J  # noqa: E402


def front_chain_matrix(args: dict, n: int) -> np.ndarray:
    p = np.zeros((n, n))
    for f in range(n):
        for t in range(args["chain_p"].shape[1]):
            p[f, args["chain_next"][f, t]] += args["chain_p"][f, t]
    return p


def solve(args, shape, tolerance_J, sweeps, accelerate=None, report=None):
    """Modified policy iteration with an optional step after each evaluation block."""
    value, policy = _gap_innermost(shape, float), _gap_innermost(shape, np.int64)
    value[...], policy[...] = 0.0, 0
    new_value, new_policy = _gap_innermost(shape, float), _gap_innermost(shape, np.int64)
    total, start = 0, time.perf_counter()
    for improvement in range(1, 5000):
        kernels.stationary_sweep(
            value, policy, True, **args, out_value=new_value, out_policy=new_policy
        )
        total += 1
        residual = _residual(new_value, value)
        value, new_value = new_value, value
        policy, new_policy = new_policy, policy
        if residual < tolerance_J:
            break
        for s in range(sweeps):
            kernels.stationary_sweep(
                value, policy, False, **args, out_value=new_value, out_policy=new_policy
            )
            total += 1
            if s == sweeps - 1:
                if report is not None:
                    report(improvement, new_value, value)
                if accelerate is not None:
                    accelerate(improvement, residual, new_value, value)
            value, new_value = new_value, value
    return np.ascontiguousarray(value), improvement, total, time.perf_counter() - start


def compare(name, x, truth, improvements, sweeps, seconds) -> None:
    fx, ft = x < INFEASIBLE_THRESHOLD_J, truth < INFEASIBLE_THRESHOLD_J
    both = fx & ft
    diff = np.abs(x - truth)[both] if both.any() else np.array([np.nan])
    print(
        f"{name:28s} {improvements:5d} improvements {sweeps:6d} sweeps {seconds:6.1f} s; "
        f"feasibility changed {int((fx != ft).sum())} of {int(ft.sum())}; "
        f"max |V - reference| {diff.max():.2f} J"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="40x2", help="gap step x speed step (default 40x2)")
    args_cli = parser.parse_args()
    gap_step, speed_step = (float(v) for v in args_cli.grid.split("x"))
    config = Config()
    config = config.replace(
        dp=dataclasses.replace(config.dp, gap_step_m=gap_step, speed_step_mps=speed_step)
    )
    grid, chain = problem(config)
    dp, gamma = config.dp, config.dp.discount
    args = {**grid.kernel_arguments(), **chain_arguments(chain, grid.dt_s), "discount": gamma}
    n_front = chain.axis.n
    shape = (grid.gap.n, grid.speed.n, n_front)
    chain_p = front_chain_matrix(args, n_front)
    eig = np.sort(np.abs(np.linalg.eigvals(chain_p)))[::-1]
    print(f"grid {shape}; front-speed chain's largest |eigenvalues|: {np.round(eig[:7], 4)}")

    def slow_modes(improvement, new, old):
        if improvement == 31:
            both = (new < INFEASIBLE_THRESHOLD_J) & (old < INFEASIBLE_THRESHOLD_J)
            change = (new - old)[both]
            median = np.median(change)
            near = np.mean(np.abs(change - median) <= 0.05 * abs(median))
            off = both & (np.abs(new - old - median) > 0.05 * abs(median))
            print(
                f"improvement 31: median one-sweep change {median:.0f} J, {near:.0%} within 5 %; "
                f"of the {int(off.sum())} others, {int(off[:, :, -1].sum())} at the top front "
                f"speed ({chain.axis.max:g} m/s)"
            )

    truth, *rest = solve(args, shape, 0.01, dp.evaluation_sweeps)
    compare("reference (to 0.01 J)", truth, truth, *rest)
    plain = solve(args, shape, dp.tolerance_J, dp.evaluation_sweeps, report=slow_modes)
    compare("as solved (to the tolerance)", plain[0], truth, *plain[1:])

    def extrapolate(improvement, residual, new, old):
        both = (new < INFEASIBLE_THRESHOLD_J) & (old < INFEASIBLE_THRESHOLD_J)
        new[both] += gamma / (1.0 - gamma) * (new - old)[both]

    result = solve(args, shape, dp.tolerance_J, dp.evaluation_sweeps, extrapolate)
    compare("extrapolated", result[0], truth, *result[1:])

    system = np.eye(n_front) - gamma * chain_p

    def front_correction(improvement, residual, new, old):
        if residual >= 1e5:
            return
        both = (new < INFEASIBLE_THRESHOLD_J) & (old < INFEASIBLE_THRESHOLD_J)
        change = new - old
        mean = np.array(
            [
                np.median(change[:, :, f][both[:, :, f]]) if both[:, :, f].any() else 0.0
                for f in range(n_front)
            ]
        )
        error = np.linalg.solve(system, mean)  # V* - V_old, if it were a function of v_f
        new[both] = (new + (error - mean)[None, None, :])[both]

    result = solve(args, shape, dp.tolerance_J, dp.evaluation_sweeps, front_correction)
    compare("front-speed correction", result[0], truth, *result[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
