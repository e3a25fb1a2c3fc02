"""Accelerations of the stationary DP for its slow error modes ([dp] solver = "accelerated";
see docs/experiments.md, "DP solve time").

With a discount of 0.999 value iteration shrinks an error along an eigenvalue-1 mode of the
policy's chain by only 0.1 % a sweep, and the front-speed chain itself mixes about as slowly.
What is removed:

- **Absorbing front speeds** (never seen in the training cycles: the chain keeps them,
  P(v_f | v_f) = 1). Their slices V(:, :, f) depend on nothing else and, the front speed being
  constant, every gap the host holds is its own closed class. Each slice is a deterministic
  2-D problem, solved here exactly by policy iteration with a sparse LU evaluation.
- **Errors smooth in the gap, per front speed** (the constant mode among them): a two-grid
  correction, :func:`front_speed_correction`, every :data:`CORRECTION_EVERY_SWEEPS`
  evaluation sweeps. After a sweep of the policy from ``V0`` to ``V = c + gamma P V0`` the
  error ``e = V* - V0`` solves ``(I - gamma P) e = r``, ``r = V - V0``. With ``e = Phi z``,
  ``Phi`` the basis (1, u) per front speed (u the gap scaled to [0, 1]), the Galerkin
  equations over the settled states S (value below :data:`SETTLED_VALUE_SHARE` of the
  infeasible cost) are ``(Phi' Phi - gamma Phi' P Phi) z = Phi' r``, ``Phi' P Phi`` taken
  exactly from the policy's transitions into S (what leaves S counts as no error: the states
  next to the feasible set's edge, whose values are mostly the infeasible cost). Then
  ``V* ~ V0 + Phi z ~ V + Phi (z - (Phi' Phi)^-1 Phi' r)``. The correction changes only how
  fast the sweeps converge, not their fixed point or the stopping test. Two guards: it starts
  once the greedy residual is below :data:`SETTLED_RESIDUAL_SHARE` of the median feasible
  value (before, the infeasible set is still spreading and its edge dominates the changes),
  and it never lifts a state to the infeasibility threshold (a region all at the infeasible
  cost is a fixed point of the capped backup: a state pushed there would stay).
- **The tail's creep**: once an improvement changes few moves (:data:`TAIL_CHANGE_SHARE`),
  what is left is the better policy moving a gap cell per improvement along a column (a host
  closing on a front car that stopped far ahead); greedy sweeps over only the columns that
  changed carry it along (:func:`follow_policy_creep`), and a shorter evaluation block
  (:data:`TAIL_EVALUATION_SWEEPS`) follows.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg

from . import kernels
from .moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J

#: the accelerated solver's revision, in the inputs hash of its tables: raised when it reaches a
#: different table (within the tolerance), so that a table cached by an older revision is solved
#: again (2: the correction linear in the gap, the tail's creep)
REVISION = 2
#: evaluation sweeps between two front-speed corrections (and one after the last sweep)
CORRECTION_EVERY_SWEEPS = 10
#: the front-speed correction starts once the greedy residual is below this share of the
#: median feasible value
SETTLED_RESIDUAL_SHARE = 0.01
#: an improvement that changes the moves of at most this share of the states starts a short
#: evaluation block (the tail, where the policy creeps a cell per improvement)
TAIL_CHANGE_SHARE = 3e-4
#: evaluation sweeps after such an improvement
TAIL_EVALUATION_SWEEPS = 10
#: greedy sweeps at most over the columns whose moves changed, after a tail improvement
CREEP_SWEEPS_MAX = 200
#: the correction's statistics are taken over the states whose value is below this share of
#: the infeasible cost (little chance of ending infeasible)
SETTLED_VALUE_SHARE = 0.02
#: policy-iteration steps at most for one absorbing slice
SLICE_MAX_IMPROVEMENTS = 1000
#: greedy sweeps before each exact evaluation of a slice's policy: they carry an improvement
#: further than one step, so that fewer sparse LU factorisations are needed
SLICE_GREEDY_SWEEPS = 20


def absorbing_front_speeds(chain_matrix: np.ndarray) -> list[int]:
    """The front-speed indices the chain never leaves (P(f | f) = 1)."""
    return [int(f) for f in np.flatnonzero(np.diag(chain_matrix) == 1.0)]


def slice_arguments(sweep_arguments: dict, front_dx_m: float) -> dict:
    """The sweeps' arguments for one front speed the chain keeps (``front_dx_m`` per step):
    a one-state chain, for value arrays of shape (nd, nv, 1)."""
    return {
        **sweep_arguments,
        "chain_p": np.ones((1, 1)),
        "chain_next": np.zeros((1, 1), dtype=np.int64),
        "front_dx": np.full((1, 1), front_dx_m),
    }


def solve_absorbing_slice(
    sweep_arguments: dict, front_dx_m: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, int]:
    """V(:, :, f) and its policy for a front speed the chain keeps (``front_dx_m`` per step),
    by policy iteration with exact evaluation (after :data:`SLICE_GREEDY_SWEEPS` greedy sweeps
    each); it ends when a greedy sweep of an exactly evaluated policy keeps every move.
    Returns (value, policy, exact evaluations + 1)."""
    args = slice_arguments(sweep_arguments, front_dx_m)
    nd, nv = shape
    value, policy = np.zeros((nd, nv, 1)), np.zeros((nd, nv, 1), dtype=np.int64)
    greedy_value, greedy_policy = np.empty_like(value), np.empty_like(policy)
    improvement = 0
    for improvement in range(1, SLICE_MAX_IMPROVEMENTS + 1):
        for sweep in range(SLICE_GREEDY_SWEEPS):
            kernels.stationary_sweep(
                value, policy, True, **args, out_value=greedy_value, out_policy=greedy_policy
            )
            evaluated = sweep == 0 and improvement > 1  # the value is the policy's, exactly
            if evaluated and np.array_equal(greedy_policy, policy):
                return greedy_value[:, :, 0], policy[:, :, 0], improvement
            value[...], policy[...] = greedy_value, greedy_policy
        value = _policy_value(args, policy, value >= INFEASIBLE_COST_J)
    return value[:, :, 0], policy[:, :, 0], improvement


def _policy_value(args: dict, policy: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """The value of ``policy`` (a one-front-speed problem), states in ``pinned`` held at the
    infeasible cost: (I - gamma P) V = c by sparse LU, then capped at that cost."""
    rows, cols, weights, rhs, free = _policy_matrix(
        np.ascontiguousarray(policy[:, :, 0]),
        np.ascontiguousarray(pinned[:, :, 0]),
        args["cost"],
        args["next_index"],
        args["next_weight"],
        args["host_dx"],
        float(args["front_dx"][0, 0]),
        args["gap_points"],
        args["gap_cost"],
        args["margin"],
        float(args["gap_max"]),
        float(args["far_price"]),
        float(args["discount"]),
    )
    unknown = np.flatnonzero(free)
    index = np.full(free.size, -1, dtype=np.int64)
    index[unknown] = np.arange(unknown.size)
    known = index[cols] < 0  # a node held at the infeasible cost: a constant
    b = rhs.copy()
    np.add.at(b, rows[known], weights[known] * INFEASIBLE_COST_J)
    matrix = sparse.csc_matrix(
        (-weights[~known], (index[rows[~known]], index[cols[~known]])),
        shape=(unknown.size, unknown.size),
    ) + sparse.identity(unknown.size, format="csc")
    out = np.full(free.size, INFEASIBLE_COST_J)
    if unknown.size:
        # the states are numbered gap-major and a step moves a few cells in gap and speed:
        # the matrix is banded, and its natural order fills in less than COLAMD's
        lu = sparse_linalg.splu(matrix, permc_spec="NATURAL")
        out[unknown] = np.minimum(lu.solve(b[unknown]), INFEASIBLE_COST_J)
    return out.reshape(policy.shape)


@numba.njit(cache=True)
def _policy_matrix(
    policy, pinned, cost, next_index, next_weight, host_dx, front_dx, gap_points, gap_cost,
    margin, gap_max, far_price, discount,
):  # fmt: skip
    """gamma P of a policy on one front speed as (row, column, weight) triplets over the flat
    (gap, speed) states, the stage cost plus the discounted infeasible cost of leaving the
    feasible set, and which states are unknowns. The interpolation is the per-state one of
    :func:`.kernels._next_value` (the sweeps' stencils agree with it to rounding)."""
    nd, nv = policy.shape
    size = nd * nv * 4
    rows = np.empty(size, np.int64)
    cols = np.empty(size, np.int64)
    weights = np.empty(size)
    rhs = np.zeros(nd * nv)
    free = np.zeros(nd * nv, np.bool_)
    gap_min = gap_points[0]
    gap_step = gap_points[1] - gap_points[0]
    n = 0
    for i in range(nd):
        for j in range(nv):
            s = i * nv + j
            if gap_points[i] <= margin[j] or pinned[i, j]:
                continue
            free[s] = True
            m = policy[i, j]
            d_next = gap_points[i] + front_dx - host_dx[j, m]
            b = cost[j, m] + gap_cost[i]
            for side in range(2):
                jp = next_index[j, m] + side
                w_speed = 1.0 - next_weight[j, m] if side == 0 else next_weight[j, m]
                if w_speed == 0.0:
                    continue
                if d_next <= margin[jp] or (d_next > gap_max and far_price <= 0.0):
                    b += discount * w_speed * INFEASIBLE_COST_J
                    continue
                if d_next > gap_max:  # the value at the largest gap plus the far price
                    b += discount * w_speed * far_price * (d_next - gap_max)
                    rows[n], cols[n] = s, (nd - 1) * nv + jp
                    weights[n] = discount * w_speed
                    n += 1
                    continue
                k, w_gap = kernels.gap_cell(d_next, gap_min, gap_step, nd)
                for kk, w in ((k, 1.0 - w_gap), (k + 1, w_gap)):
                    if w != 0.0:
                        rows[n] = s
                        cols[n] = kk * nv + jp
                        weights[n] = discount * w_speed * w
                        n += 1
            rhs[s] = b
    return rows[:n], cols[:n], weights[:n], rhs, free


def front_speed_correction(
    value: np.ndarray,
    last_change: np.ndarray,
    free: np.ndarray,
    policy: np.ndarray,
    sweep_arguments: dict,
) -> bool:
    """Add the coarse correction ``Phi w`` to the ``free`` states of ``value`` (nd, nv, nvf)
    after a sweep of ``policy`` that changed them by ``last_change``; ``Phi`` is the basis
    (1, gap) per front speed (see the module docstring). Returns whether it did."""
    settled = free & (value < SETTLED_VALUE_SHARE * INFEASIBLE_COST_J)
    a = sweep_arguments
    gram, moments, operator = _coarse_system(
        last_change, settled, policy, a["next_index"], a["next_weight"], a["host_dx"],
        a["chain_p"], a["chain_next"], a["front_dx"], a["gap_points"], a["margin"],
        float(a["gap_max"]), float(a["far_price"]),
    )  # fmt: skip
    determinant = gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] ** 2
    live = np.flatnonzero(determinant > 1e-9 * np.maximum(gram[:, 0, 0], 1.0) ** 2)
    if live.size == 0:
        return False
    n = live.size
    blocks = gram[live]  # (n, 2, 2)
    coarse = -float(a["discount"]) * operator[np.ix_(live, [0, 1], live, [0, 1])]
    coarse = coarse.reshape(2 * n, 2 * n)
    for k in range(n):
        coarse[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] += blocks[k]
    rhs = moments[live].reshape(2 * n)
    error = np.linalg.solve(coarse, rhs).reshape(n, 2)
    weights = np.zeros((value.shape[2], 2))
    weights[live] = error - np.linalg.solve(blocks, moments[live][:, :, None])[:, :, 0]
    u = _gap_coordinate(a["gap_points"])[:, None, None]
    corrected = value + weights[:, 0] + u * weights[:, 1]
    lifted = free & (corrected < INFEASIBLE_THRESHOLD_J)
    value[lifted] = corrected[lifted]
    return True


@numba.njit(cache=True)
def _gap_coordinate(gap_points: np.ndarray) -> np.ndarray:
    """The gap basis function: 0 at the first gap node, 1 at the last."""
    return (gap_points - gap_points[0]) / (gap_points[-1] - gap_points[0])


@numba.njit(cache=True, parallel=True)
def _coarse_system(
    change, settled, policy, next_index, next_weight, host_dx, chain_p, chain_next, front_dx,
    gap_points, margin, gap_max, far_price,
):  # fmt: skip
    """The Galerkin system of the coarse correction over the ``settled`` states, per front
    speed f and basis function b in (1, u), u the gap scaled to [0, 1]: ``gram[f, b, b']`` =
    sum of b b', ``moments[f, b]`` = sum of b times ``change``, and ``operator[f, b, f', b']``
    = sum of b times P b' (the policy's transitions into settled nodes, linear in the gap).

    Like the sweeps (:func:`.kernels._add_column_values`) it takes each run of settled gaps
    with the same move in a (speed, front speed) column at once: per transition the next gaps
    lie the same fraction of a cell past their nodes."""
    nd, nv, nvf = settled.shape
    gram = np.zeros((nvf, 2, 2))
    moments = np.zeros((nvf, 2))
    operator = np.zeros((nvf, 2, nvf, 2))
    u_of = _gap_coordinate(gap_points)
    for f in numba.prange(nvf):
        to = np.zeros((nvf, 2, 2))  # operator[f] with the next front speed first
        for j in range(nv):
            lo = 0
            while lo < nd:
                if not settled[lo, j, f]:
                    lo += 1
                    continue
                m, hi = policy[lo, j, f], lo + 1
                while hi < nd and settled[hi, j, f] and policy[hi, j, f] == m:
                    hi += 1
                for i in range(lo, hi):
                    gram[f, 0, 0] += 1.0
                    gram[f, 0, 1] += u_of[i]
                    gram[f, 1, 1] += u_of[i] * u_of[i]
                    moments[f, 0] += change[i, j, f]
                    moments[f, 1] += u_of[i] * change[i, j, f]
                for t in range(chain_p.shape[1]):
                    if chain_p[f, t] == 0.0:
                        continue
                    lp = chain_next[f, t]
                    shift = front_dx[f, t] - host_dx[j, m]
                    for side in range(2):
                        jp = next_index[j, m] + side
                        w_speed = next_weight[j, m] if side else 1.0 - next_weight[j, m]
                        if w_speed == 0.0:
                            continue
                        sums = _settled_mass(
                            lo, hi, shift, settled[:, jp, lp], margin[jp], gap_points, gap_max,
                            far_price, u_of,
                        )  # fmt: skip
                        weight = chain_p[f, t] * w_speed
                        for b in range(4):
                            to[lp, b // 2, b % 2] += weight * sums[b]
                lo = hi
        gram[f, 1, 0] = gram[f, 0, 1]
        for lp in range(nvf):
            operator[f, :, lp, :] = to[lp]
    return gram, moments, operator


@numba.njit(cache=True, inline="always")
def _settled_mass(
    lo, hi, shift, settled_column, margin, gap_points, gap_max, far_price, u_of
):  # fmt: skip
    """Over the gaps ``lo <= i < hi`` of a column, the sums of b(i) times b' at the next gap
    ``gap_i + shift`` (linear between nodes, zero at nodes not settled, at or inside
    ``margin`` and past ``gap_max`` unless priced there: then b' at the last node), for
    (b, b') = (1, 1), (1, u), (u, 1), (u, u)."""
    nd = settled_column.shape[0]
    offset, w = kernels.stencil_cell(shift, gap_points)
    s11, s1u, su1, suu = 0.0, 0.0, 0.0, 0.0
    for i in range(lo, hi):
        d_next = gap_points[i] + shift
        if d_next <= margin or (d_next > gap_max and far_price <= 0.0):
            continue
        k = i + offset
        if k >= nd - 1:  # at or past the last node: feasible only on it
            mass = 1.0 if settled_column[nd - 1] else 0.0
            mass_u = mass * u_of[nd - 1]
        else:
            below = 1.0 - w if settled_column[k] else 0.0
            above = w if settled_column[k + 1] else 0.0
            mass, mass_u = below + above, below * u_of[k] + above * u_of[k + 1]
        s11 += mass
        s1u += mass_u
        su1 += u_of[i] * mass
        suu += u_of[i] * mass_u
    return s11, s1u, su1, suu


def evaluation_block(evaluation_sweeps: int, changed_moves: np.ndarray) -> int:
    """How many evaluation sweeps follow a greedy sweep that changed the moves where
    ``changed_moves`` (bool, per state): :data:`TAIL_EVALUATION_SWEEPS` once it changes few,
    else ``evaluation_sweeps``."""
    few = np.count_nonzero(changed_moves) <= TAIL_CHANGE_SHARE * changed_moves.size
    return min(evaluation_sweeps, TAIL_EVALUATION_SWEEPS) if few else evaluation_sweeps


def follow_policy_creep(
    value: np.ndarray, policy: np.ndarray, columns: np.ndarray, sweep_arguments: dict
) -> int:
    """Greedy sweeps over only the (speed, front speed) ``columns`` (bool, (nv, nvf): those
    whose moves the last sweep changed), then over those each of them changed, while any
    change (at most :data:`CREEP_SWEEPS_MAX`), in place. In the tail an improvement moves the
    better policy one gap cell along a column (a host closing on a front car that stopped far
    ahead); this carries it along the column without full sweeps. Returns the sweeps done."""
    out_value, out_policy = np.empty_like(value), np.empty_like(policy)  # the same layout
    out_value[...], out_policy[...] = value, policy
    sweeps = 0
    while columns.any() and sweeps < CREEP_SWEEPS_MAX:
        kernels.stationary_sweep(
            value, policy, True, **sweep_arguments, out_value=out_value, out_policy=out_policy,
            columns_to_sweep=columns,
        )  # fmt: skip
        swept = columns
        columns = (out_policy != policy).any(axis=0)
        # the outputs differ from the inputs only in the columns swept
        value[:, swept], policy[:, swept] = out_value[:, swept], out_policy[:, swept]
        sweeps += 1
    return sweeps


def correction_is_due(residual_J: float, value: np.ndarray) -> bool:
    """Whether the greedy residual has fallen below :data:`SETTLED_RESIDUAL_SHARE` of the
    median feasible value (the front-speed correction's start)."""
    feasible = value[value < INFEASIBLE_THRESHOLD_J]
    return feasible.size > 0 and residual_J < SETTLED_RESIDUAL_SHARE * float(np.median(feasible))
