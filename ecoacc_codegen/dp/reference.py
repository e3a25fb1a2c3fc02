"""The textbook DP backup in plain numpy: the reference the compiled sweeps are checked against.

``V(d, v, v_f) = min_m C(v, m) + w d dt + gamma sum_t P(v_f, t) V(d + dx_f - dx_h, v+, v_f+)``
with the expectation inside the minimum, the gap and the next speed interpolated linearly and
the infeasible cost outside the feasible set, as :func:`.kernels.stationary_sweep` states
it (the same operations in the same order, but for the interpolation weight, which the sweep
rounds once per column: one greedy backup agrees to 1e-12 relative, with the same moves).
Vectorised over the states, looped over moves and front-speed transitions: slow, for small
grids (the benchmark's reference solve and the tests).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .engine import CarFollowingGrid, chain_arguments
from .markov import FrontSpeedChain
from .moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J


def _gap_value(value, d_next, speed_index, front_index, args) -> np.ndarray:
    """V(d_next, v_speed_index, v_f,front_index), linear in the gap; infeasible inside the
    margin; beyond the largest gap V there plus ``far_price`` per metre (infeasible if 0)."""
    gap = args["gap_points"]
    nd = gap.size
    pos = (d_next - gap[0]) / (gap[1] - gap[0])
    k = np.where(pos >= nd - 1, nd - 2, np.trunc(np.maximum(pos, 0.0))).astype(np.int64)
    w = pos - k
    j = np.broadcast_to(speed_index[None, :, None], d_next.shape)
    f = np.broadcast_to(front_index[None, None, :], d_next.shape)
    out = np.minimum((1.0 - w) * value[k, j, f] + w * value[k + 1, j, f], INFEASIBLE_COST_J)
    margin = args["margin"][speed_index][None, :, None]
    beyond = d_next - args["gap_max"]
    price = args["far_price"]
    out = np.where(beyond > 0.0, value[nd - 1, j, f] + price * beyond, out)
    out = np.minimum(out, INFEASIBLE_COST_J)
    outside = (d_next <= margin) | ((beyond > 0.0) & (price <= 0.0))
    return np.where(outside, INFEASIBLE_COST_J, out)


def backup(value: np.ndarray, args: dict) -> tuple[np.ndarray, np.ndarray]:
    """One greedy Bellman backup of the whole table: (new value, argmin move)."""
    nv = value.shape[1]
    gap = args["gap_points"]
    best = np.full(value.shape, np.inf)
    best_move = np.zeros(value.shape, dtype=np.int64)
    top_speed = nv - 1
    for m in range(args["cost"].shape[1]):
        jp = args["next_index"][:, m]
        wv = args["next_weight"][:, m][None, :, None]
        expected = np.zeros(value.shape)
        for t in range(args["chain_p"].shape[1]):
            p = args["chain_p"][:, t][None, None, :]
            lp = args["chain_next"][:, t]
            d_next = (
                gap[:, None, None]
                + args["front_dx"][:, t][None, None, :]
                - args["host_dx"][:, m][None, :, None]
            )
            lower = _gap_value(value, d_next, jp, lp, args)
            upper = _gap_value(value, d_next, np.minimum(jp + 1, top_speed), lp, args)
            mixed = np.where(wv > 0.0, (1.0 - wv) * lower + wv * upper, lower)
            expected = np.where(p == 0.0, expected, expected + p * mixed)
        q = args["cost"][:, m][None, :, None] + args["gap_cost"][:, None, None]
        q = q + args["discount"] * expected
        q = np.where(args["move_ok"][:, m][None, :, None], q, np.inf)
        better = q < best
        best = np.where(better, q, best)
        best_move = np.where(better, m, best_move)
    pinned = gap[:, None] <= args["margin"][None, :]
    new_value = np.where(pinned[:, :, None], INFEASIBLE_COST_J, np.minimum(best, INFEASIBLE_COST_J))
    return new_value, np.where(pinned[:, :, None], 0, best_move)


def solver_arguments(grid: CarFollowingGrid, chain: FrontSpeedChain, discount: float) -> dict:
    """The arrays of :func:`backup` (the compiled sweeps' arguments)."""
    return {**grid.kernel_arguments(), **chain_arguments(chain, grid.dt_s), "discount": discount}


@dataclass(frozen=True)
class ReferenceSolution:
    value_J: np.ndarray
    sweeps: int
    residual_J: float
    seconds: float


def reference_value_iteration(
    grid: CarFollowingGrid,
    chain: FrontSpeedChain,
    discount: float,
    tolerance_J: float,
    max_sweeps: int = 100_000,
) -> ReferenceSolution:
    """Plain value iteration from zero (a greedy backup per sweep) to ``tolerance_J``."""
    args = solver_arguments(grid, chain, discount)
    value = np.zeros((grid.gap.n, grid.speed.n, chain.axis.n))
    start = time.perf_counter()
    residual = np.inf
    sweep = 0
    for sweep in range(1, max_sweeps + 1):  # noqa: B007 (reported after the loop)
        new_value, _ = backup(value, args)
        both = (new_value < INFEASIBLE_THRESHOLD_J) & (value < INFEASIBLE_THRESHOLD_J)
        residual = float(np.max(np.abs(new_value - value)[both])) if both.any() else 0.0
        value = new_value
        if residual < tolerance_J:
            break
    return ReferenceSolution(value, sweep, residual, time.perf_counter() - start)
