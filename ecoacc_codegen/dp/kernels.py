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
def gap_cell(d_next: float, gap_min: float, gap_step: float, nd: int) -> tuple[int, float]:
    """The gap grid's cell of ``d_next`` (its lower node, the last cell at the top) and the
    linear-interpolation weight of the node above."""
    pos = (d_next - gap_min) / gap_step
    k = nd - 2 if pos >= nd - 1 else int(pos)
    return k, pos - k


@numba.njit(cache=True, inline="always")
def stencil_cell(shift_m: float, gap_points: np.ndarray) -> tuple[int, float]:
    """For next gaps ``gap_i + shift_m`` on the uniform gap grid: the node offset (the next
    gap lies in the cell above node ``i + offset``) and the interpolation weight of the node
    above, the same for every gap of a column."""
    cells = shift_m / (gap_points[1] - gap_points[0])
    offset = int(np.floor(cells))
    return offset, cells - offset


@numba.njit(cache=True, inline="always")
def edge_value(
    at_gap: float, top: float, d_next: float, margin: float, gap_max: float, far_price: float
) -> float:
    """``at_gap`` (V interpolated at ``d_next``) inside the feasible set; the infeasible cost
    at or inside ``margin``; beyond ``gap_max``, ``top`` (V at ``gap_max``) plus ``far_price``
    per metre beyond, or the infeasible cost where ``far_price`` is 0."""
    if d_next <= margin:
        return INF
    if d_next > gap_max:
        if far_price <= 0.0:
            return INF
        return min(top + far_price * (d_next - gap_max), INF)
    return min(at_gap, INF)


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
    far_price: float,
) -> float:
    """V(d_next, v_jp, v_f,lp), linear in the gap, outside the feasible set as
    :func:`edge_value` says."""
    if d_next <= margin or d_next > gap_max:
        top = value[value.shape[0] - 1, jp, lp]  # V at gap_max: read only off the window
        return edge_value(top, top, d_next, margin, gap_max, far_price)
    k, w = gap_cell(d_next, gap_min, gap_step, value.shape[0])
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
    far_price: float,
) -> float:
    """V(d_next, v+, v_f,lp) with v+ between speed nodes jp and jp + 1 (weight wv)."""
    out = _gap_value(value, d_next, jp, lp, gap_min, gap_step, margin[jp], gap_max, far_price)
    if wv > 0.0:
        upper = _gap_value(
            value, d_next, jp + 1, lp, gap_min, gap_step, margin[jp + 1], gap_max, far_price
        )
        out = (1.0 - wv) * out + wv * upper
    return out


@numba.njit(cache=True, inline="always")
def _add_column_values(
    expected: np.ndarray,
    lo: int,
    hi: int,
    column: np.ndarray,
    weight: float,
    margin: float,
    front_dx: float,
    host_dx: float,
    gap_points: np.ndarray,
    gap_max: float,
    far_price: float,
) -> None:
    """``expected[i] += weight * V(d_next)`` for ``lo <= i < hi``, with
    ``d_next = gap_i + front_dx - host_dx`` and V linear in the gap along ``column`` (one
    host speed, one front speed); at or inside ``margin`` and beyond ``gap_max`` as
    :func:`edge_value` decides it.

    On the uniform gap grid every ``d_next`` of the column lies the same fraction of a cell
    past its node, so the node offset and the weight are found once from the shift: a
    stencil over contiguous values that the compiler vectorises. It rounds the weight once
    per column where :func:`_gap_value` rounds it per state: the sums agree to 1e-12
    relative (``tests/test_dp.py``); which next gaps are feasible is decided per state."""
    nd = column.shape[0]
    offset, w = stencil_cell(front_dx - host_dx, gap_points)
    # gaps whose next gap falls in a cell of the grid (node i + offset and the one above)
    first = min(max(lo, -offset), hi)
    last = max(min(hi, nd - 1 - offset), first)
    for i in range(lo, first):
        expected[i] += weight * INF
    out = expected[first:last]
    gaps = gap_points[first:last]
    below = column[first + offset : last + offset]
    above = column[first + offset + 1 : last + offset + 1]
    top = column[nd - 1]
    for q in range(last - first):
        d_next = gaps[q] + front_dx - host_dx
        at_gap = (1.0 - w) * below[q] + w * above[q]
        out[q] += weight * edge_value(at_gap, top, d_next, margin, gap_max, far_price)
    for i in range(last, hi):  # the next gap at or past the last node: V there, or beyond
        d_next = gap_points[i] + front_dx - host_dx
        expected[i] += weight * edge_value(top, top, d_next, margin, gap_max, far_price)


@numba.njit(cache=True, inline="always")
def _expected_values(
    expected: np.ndarray,
    scratch: np.ndarray,
    lo: int,
    hi: int,
    columns: np.ndarray,
    jp: int,
    wv: float,
    host_dx: float,
    f: int,
    chain_p: np.ndarray,
    chain_next: np.ndarray,
    front_dx: np.ndarray,
    margin: np.ndarray,
    gap_points: np.ndarray,
    gap_max: float,
    far_price: float,
) -> None:
    """``expected[lo:hi]``: E[V(d_next, v+, v_f+)] over the front speed's transitions from
    ``f`` for one move (next speed between nodes ``jp`` and ``jp + 1``, weight ``wv``), at
    the gaps ``lo <= i < hi``; ``columns`` is V stored (nv, nvf, nd), gap innermost."""
    expected[lo:hi] = 0.0
    for t in range(chain_p.shape[1]):
        p = chain_p[f, t]
        if p == 0.0:
            continue
        lp = chain_next[f, t]
        fdx = front_dx[f, t]
        if wv > 0.0:
            scratch[lo:hi] = 0.0
            _add_column_values(
                scratch, lo, hi, columns[jp, lp], 1.0 - wv, margin[jp], fdx, host_dx,
                gap_points, gap_max, far_price,
            )  # fmt: skip
            _add_column_values(
                scratch, lo, hi, columns[jp + 1, lp], wv, margin[jp + 1], fdx, host_dx,
                gap_points, gap_max, far_price,
            )  # fmt: skip
            for i in range(lo, hi):
                expected[i] += p * scratch[i]
        else:
            _add_column_values(
                expected, lo, hi, columns[jp, lp], p, margin[jp], fdx, host_dx, gap_points,
                gap_max, far_price,
            )  # fmt: skip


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
    far_price: float,
    discount: float,
    out_value: np.ndarray,
    out_policy: np.ndarray,
    columns_to_sweep: np.ndarray | None = None,
) -> None:
    """One Bellman sweep of the stationary problem (greedy: min over moves; else ``policy``).

    Shapes: value/policy/out (nd, nv, nvf); cost, next_index, next_weight, host_dx,
    move_ok (nv, m); chain_p, chain_next, front_dx (nvf, t); gap_points, gap_cost (nd,);
    margin (nv,) per speed; ``columns_to_sweep`` (nv, nvf) bool, if given: only those
    (speed, front speed) columns are swept, the others' outputs are left as they are.

    Each (speed, front speed) column is computed whole, the gap innermost: a greedy sweep
    takes each move over all gaps at once; an evaluating sweep takes each run of gaps with
    the same move at once. Per state the arithmetic and its order are those of the textbook
    backup (moves in index order, the first best kept; transitions in chain order) but for
    the interpolation weight (:func:`_add_column_values`); it is fastest with V stored
    gap-fastest.
    """
    nd, nv, nvf = value.shape
    n_moves = cost.shape[1]
    columns = value.transpose(1, 2, 0)
    for j in numba.prange(nv):
        best = np.empty(nd)
        best_move = np.zeros(nd, np.int64)
        expected = np.empty(nd)
        scratch = np.empty(nd)
        first = 0  # the gaps below are inside the margin at this speed: infeasible
        while first < nd and gap_points[first] <= margin[j]:
            first += 1
        for f in range(nvf):
            if columns_to_sweep is not None and not columns_to_sweep[j, f]:
                continue
            best[:] = np.inf
            best_move[:] = 0
            lo = first
            while lo < nd:
                hi, m, last_move = nd, 0, n_moves
                if not greedy:  # the run of gaps that share the policy's move
                    m = policy[lo, j, f]
                    hi, last_move = lo + 1, m + 1
                    while hi < nd and policy[hi, j, f] == m:
                        hi += 1
                for move in range(m, last_move):
                    if not move_ok[j, move]:
                        continue
                    _expected_values(
                        expected, scratch, lo, hi, columns, next_index[j, move],
                        next_weight[j, move], host_dx[j, move], f, chain_p, chain_next,
                        front_dx, margin, gap_points, gap_max, far_price,
                    )  # fmt: skip
                    c = cost[j, move]
                    if greedy:
                        for i in range(lo, hi):
                            q = c + gap_cost[i] + discount * expected[i]
                            if q < best[i]:
                                best[i] = q
                                best_move[i] = move
                    else:  # the one move of the run: no comparison (q is finite)
                        for i in range(lo, hi):
                            best[i] = c + gap_cost[i] + discount * expected[i]
                            best_move[i] = move
                lo = hi
            for i in range(first):
                out_value[i, j, f] = INF
                out_policy[i, j, f] = 0
            for i in range(first, nd):
                out_value[i, j, f] = min(best[i], INF)
                out_policy[i, j, f] = best_move[i]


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
    far_price: float,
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
                        far_price,
                    )
                )
                if q < best:
                    best = q
                    best_move = m
            out_value[i, j] = min(best, INF)
            out_policy[i, j] = best_move
