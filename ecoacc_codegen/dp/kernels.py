"""Compiled inner loops of the DP engine (numba; a pure-numpy version was 30x slower).

Each function computes, for every grid state, the cost of a move plus the
(expected) value at the state it leads to, with the gap interpolated linearly
and the infeasible cost wherever the next gap leaves the feasible set. The
loops are over fixed, known bounds; ``prange`` spreads the speed axis over
the cores.
"""

from __future__ import annotations

import numba
import numpy as np

from .moves import INFEASIBLE_COST_J

INF = INFEASIBLE_COST_J


@numba.njit(cache=True, inline="always")
def _gap_value(
    value: np.ndarray,
    d_next: float,
    jp: int,
    lp: int,
    gap_min: float,
    gap_step: float,
    margin: float,
    gap_max: float,
) -> float:
    """V(d_next, v_jp, v_f,lp), linear in the gap; the infeasible cost outside the feasible set."""
    if d_next <= margin or d_next > gap_max:
        return INF
    pos = (d_next - gap_min) / gap_step
    nd = value.shape[0]
    k = nd - 2 if pos >= nd - 1 else int(pos)
    w = pos - k
    out = (1.0 - w) * value[k, jp, lp] + w * value[k + 1, jp, lp]
    return min(out, INF)


@numba.njit(cache=True, inline="always")
def _next_value(
    value: np.ndarray,
    d_next: float,
    jp: int,
    wv: float,
    lp: int,
    gap_min: float,
    gap_step: float,
    margin: np.ndarray,
    gap_max: float,
) -> float:
    """V(d_next, v+, v_f,lp) with v+ between speed nodes jp and jp + 1 (weight wv)."""
    out = _gap_value(value, d_next, jp, lp, gap_min, gap_step, margin[jp], gap_max)
    if wv > 0.0:
        upper = _gap_value(value, d_next, jp + 1, lp, gap_min, gap_step, margin[jp + 1], gap_max)
        out = (1.0 - wv) * out + wv * upper
    return out


@numba.njit(cache=True, parallel=True)
def stationary_sweep(
    value: np.ndarray,
    policy: np.ndarray,
    greedy: bool,
    cost: np.ndarray,
    next_index: np.ndarray,
    next_weight: np.ndarray,
    host_dx: np.ndarray,
    move_ok: np.ndarray,
    chain_p: np.ndarray,
    chain_next: np.ndarray,
    front_dx: np.ndarray,
    gap_points: np.ndarray,
    gap_cost: np.ndarray,
    margin: np.ndarray,
    gap_max: float,
    discount: float,
    out_value: np.ndarray,
    out_policy: np.ndarray,
) -> None:
    """One Bellman sweep of the stationary problem (greedy: min over moves; else ``policy``).

    Shapes: value/policy/out (nd, nv, nvf); cost, next_index, next_weight, host_dx,
    move_ok (nv, m); chain_p, chain_next, front_dx (nvf, t); gap_points, gap_cost (nd,);
    margin (nv,) per speed.
    """
    nd, nv, nvf = value.shape
    n_moves = cost.shape[1]
    gap_min = gap_points[0]
    gap_step = gap_points[1] - gap_points[0]
    for j in numba.prange(nv):
        for f in range(nvf):
            for i in range(nd):
                if gap_points[i] <= margin[j]:
                    out_value[i, j, f] = INF
                    out_policy[i, j, f] = 0
                    continue
                best = np.inf
                best_move = 0
                first = 0 if greedy else policy[i, j, f]
                last = n_moves if greedy else first + 1
                for m in range(first, last):
                    if not move_ok[j, m]:
                        continue
                    jp = next_index[j, m]
                    wv = next_weight[j, m]
                    expected = 0.0
                    for t in range(chain_p.shape[1]):
                        p = chain_p[f, t]
                        if p == 0.0:
                            continue
                        d_next = gap_points[i] + front_dx[f, t] - host_dx[j, m]
                        expected += p * _next_value(
                            value,
                            d_next,
                            jp,
                            wv,
                            chain_next[f, t],
                            gap_min,
                            gap_step,
                            margin,
                            gap_max,
                        )
                    q = cost[j, m] + gap_cost[i] + discount * expected
                    if q < best:
                        best = q
                        best_move = m
                out_value[i, j, f] = min(best, INF)
                out_policy[i, j, f] = best_move


@numba.njit(cache=True, parallel=True)
def time_step_sweep(
    value_next: np.ndarray,
    cost: np.ndarray,
    next_index: np.ndarray,
    next_weight: np.ndarray,
    host_dx: np.ndarray,
    move_ok: np.ndarray,
    front_dx: float,
    gap_points: np.ndarray,
    gap_cost: np.ndarray,
    margin: np.ndarray,
    gap_max: float,
    out_value: np.ndarray,
    out_policy: np.ndarray,
) -> None:
    """One backward step of the time-indexed problem: V_k from V_k+1 (nd, nv, 1)."""
    nd, nv, _ = value_next.shape
    gap_min = gap_points[0]
    gap_step = gap_points[1] - gap_points[0]
    for j in numba.prange(nv):
        for i in range(nd):
            if gap_points[i] <= margin[j]:
                out_value[i, j] = INF
                out_policy[i, j] = 0
                continue
            best = np.inf
            best_move = 0
            for m in range(cost.shape[1]):
                if not move_ok[j, m]:
                    continue
                d_next = gap_points[i] + front_dx - host_dx[j, m]
                q = (
                    cost[j, m]
                    + gap_cost[i]
                    + _next_value(
                        value_next,
                        d_next,
                        next_index[j, m],
                        next_weight[j, m],
                        0,
                        gap_min,
                        gap_step,
                        margin,
                        gap_max,
                    )
                )
                if q < best:
                    best = q
                    best_move = m
            out_value[i, j] = min(best, INF)
            out_policy[i, j] = best_move
