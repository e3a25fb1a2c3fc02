"""Vectorised DP engine for the car-following problem family (in the style of DPM / DynaProg).

State: gap ``d`` (interpolated linearly on a uniform grid), host speed ``v``
(on its grid: the input is the next grid speed, see :mod:`.moves`) and, for
the stationary problem, the front speed ``v_f`` (a Markov chain). Two solvers
share one backup:

- :func:`value_iteration`: stationary, discounted value iteration
  ``V = min_u C + gamma E[V+]`` solved by modified policy iteration (a greedy
  sweep, then a few sweeps evaluating that policy; the greedy sweep's
  residual ``max |TV - V|`` is the reported Bellman residual), optionally with
  the accelerations of :mod:`.accelerate` (``solver="accelerated"``).
- :func:`backward_induction`: time-indexed, front profile known, finite
  horizon with a terminal cost.

Infeasible states (collision or inside the safety margin, gap > gap_max, no
admissible input) carry :data:`~.moves.INFEASIBLE_COST_J` explicitly: a next
gap outside the feasible set costs exactly that, and grid nodes inside it are
pinned to it. Interpolating next to such a node mixes that cost in, so the
feasible set is resolved to one gap cell (conservative).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..config import DP_SOLVERS as SOLVERS
from ..config import ConstraintsConfig
from ..progress import progress_bar
from . import kernels
from .accelerate import (
    CORRECTION_EVERY_SWEEPS,
    absorbing_front_speeds,
    correction_is_due,
    evaluation_block,
    follow_policy_creep,
    front_speed_correction,
    solve_absorbing_slice,
)
from .grid import UniformAxis
from .markov import FrontSpeedChain
from .moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J, GridMoves


@dataclass(frozen=True)
class CarFollowingGrid:
    """The DP's state grid and what it needs of the problem."""

    gap: UniformAxis
    speed: UniformAxis
    moves: GridMoves
    constraints: ConstraintsConfig
    dt_s: float
    gap_weight_W_per_m: float = 0.0

    def kernel_arguments(self) -> dict[str, np.ndarray | float]:
        """The arrays the compiled sweeps take, in their units."""
        speeds = self.speed.points
        return {
            "cost": self.moves.cost_J,
            "next_index": self.moves.next_index,
            "next_weight": self.moves.next_weight,
            "host_dx": self.moves.host_dx_m,
            "move_ok": self.moves.feasible,
            "gap_points": self.gap.points,
            "gap_cost": self.gap_weight_W_per_m * self.gap.points * self.dt_s,
            "margin": self.constraints.standstill_gap_m + self.constraints.time_gap_s * speeds,
            "gap_max": float(self.constraints.gap_max_m),
            "far_price": float(self.constraints.gap_max_price_J_per_m),
        }


def chain_arguments(chain: FrontSpeedChain, dt_s: float) -> dict[str, np.ndarray]:
    """The chain as per-row lists of (probability, next index, front displacement)."""
    n = chain.axis.n
    width = max(1, int(np.max(np.count_nonzero(chain.matrix, axis=1))))
    p = np.zeros((n, width))
    nxt = np.zeros((n, width), dtype=np.int64)
    for row in range(n):
        cols = np.flatnonzero(chain.matrix[row])
        p[row, : cols.size] = chain.matrix[row, cols]
        nxt[row, : cols.size] = cols
    f = chain.axis.points
    return {"chain_p": p, "chain_next": nxt, "front_dx": 0.5 * (f[:, None] + f[nxt]) * dt_s}


@dataclass
class StationarySolution:
    """Value table V(d, v, v_f) and optimal-input map of the stationary problem."""

    value_J: np.ndarray  # (nd, nv, nvf)
    policy: np.ndarray  # (nd, nv, nvf) move index (a column of grid.moves)
    feasible: np.ndarray  # (nd, nv, nvf) bool
    residual_J: float
    iterations: int
    sweeps: int
    seconds: float
    state_action_evaluations: int
    converged: bool
    residual_history: list[float] = field(default_factory=list)
    solver: str = "sweeps"
    exact_front_speeds: list[int] = field(default_factory=list)  # absorbing slices, solved apart
    front_speed_corrections: int = 0
    creep_sweeps: int = 0  # greedy sweeps over only the columns whose moves changed (the tail)


def value_iteration(
    grid: CarFollowingGrid,
    chain: FrontSpeedChain,
    discount: float,
    tolerance_J: float,
    max_iterations: int,
    evaluation_sweeps: int,
    progress: bool = True,
    initial_value_J: np.ndarray | None = None,
    solver: str = "sweeps",
) -> StationarySolution:
    """Stationary discounted DP by modified policy iteration, from ``initial_value_J``
    (a coarser table's values, interpolated) or from zero. ``solver="accelerated"`` first
    solves the absorbing front speeds exactly and then corrects the error that varies with
    the front speed every few evaluation sweeps (:mod:`.accelerate`)."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown DP solver {solver!r}; known: {', '.join(SOLVERS)}")
    args = {**grid.kernel_arguments(), **chain_arguments(chain, grid.dt_s), "discount": discount}
    shape = (grid.gap.n, grid.speed.n, chain.axis.n)
    value, policy = _gap_innermost(shape, float), _gap_innermost(shape, np.int64)
    value[...], policy[...] = 0.0, 0
    if initial_value_J is not None:
        value[...] = np.minimum(np.asarray(initial_value_J, dtype=float), INFEASIBLE_COST_J)
    new_value, new_policy = _gap_innermost(shape, float), _gap_innermost(shape, np.int64)
    accelerated = solver == "accelerated"
    priced_far = float(args["far_price"])
    start = time.perf_counter()  # the slices solved apart are part of the solve
    exact = absorbing_front_speeds(chain.matrix) if accelerated else []
    _solve_apart(args, exact, value, policy)
    held = np.zeros(shape, dtype=bool)
    held[:, :, exact] = True
    everywhere = np.ones(shape[1:], dtype=bool)  # all columns: one compiled form with the creep's
    corrections = 0
    n_moves = grid.moves.cost_J.shape[1]
    history: list[float] = []
    evaluations = 0
    converged = False
    iteration = 0  # the greedy sweeps done, for the report
    sweeps = creep_sweeps = 0
    with _ResidualBar(tolerance_J, disable=not progress) as bar:
        for iteration in range(1, max_iterations + 1):  # noqa: B007 (reported after the loop)
            kernels.stationary_sweep(
                value, policy, True, **args, out_value=new_value, out_policy=new_policy,
                columns_to_sweep=everywhere,
            )  # fmt: skip
            evaluations += value.size * n_moves
            sweeps += 1
            residual = _residual(new_value, value)
            history.append(residual)
            value, new_value = new_value, value
            policy, new_policy = new_policy, policy
            bar.show(residual)
            if residual < tolerance_J:
                converged = True
                break
            block = evaluation_sweeps
            if accelerated:  # new_policy: the moves before the greedy sweep
                changed = policy != new_policy
                block = evaluation_block(evaluation_sweeps, changed)
                if block < evaluation_sweeps:
                    creep_sweeps += follow_policy_creep(value, policy, changed.any(axis=0), args)
            # the correction's basis does not hold where the far limit is priced (a gap
            # beyond it carries the largest gap's error on): it can keep the sweeps from
            # converging, so those tables are swept and solved apart only
            correcting = accelerated and priced_far <= 0.0 and correction_is_due(residual, value)
            for sweep in range(1, block + 1):
                kernels.stationary_sweep(
                    value, policy, False, **args, out_value=new_value, out_policy=new_policy,
                    columns_to_sweep=everywhere,
                )  # fmt: skip
                value, new_value = new_value, value
                evaluations += value.size
                sweeps += 1
                if correcting and (sweep % CORRECTION_EVERY_SWEEPS == 0 or sweep == block):
                    corrections += _correct(value, new_value, held, policy, args)
    value = np.ascontiguousarray(value)
    return StationarySolution(
        value_J=value,
        policy=np.ascontiguousarray(policy, dtype=np.int16),
        feasible=value < INFEASIBLE_THRESHOLD_J,
        residual_J=history[-1] if history else 0.0,
        iterations=iteration,
        sweeps=sweeps,
        seconds=time.perf_counter() - start,
        state_action_evaluations=evaluations,
        converged=converged,
        residual_history=history,
        solver=solver,
        exact_front_speeds=exact,
        front_speed_corrections=corrections,
        creep_sweeps=creep_sweeps,
    )


def _solve_apart(
    args: dict, front_speeds: list[int], value: np.ndarray, policy: np.ndarray
) -> None:
    """Fill the slices of ``front_speeds`` (absorbing) with their exact solution."""
    nd, nv, _ = value.shape
    for f in front_speeds:
        # the displacement of a front car that keeps its speed: the chain's self-transition
        front_dx_m = float(args["front_dx"][f, 0])
        v, p, _ = solve_absorbing_slice(args, front_dx_m, (nd, nv))
        value[:, :, f], policy[:, :, f] = v, p


def _correct(
    value: np.ndarray, before: np.ndarray, held: np.ndarray, policy: np.ndarray, args: dict
) -> bool:
    """The front-speed correction after the sweep of ``policy`` from ``before`` to ``value``,
    off the ``held`` slices and the infeasible states."""
    free = (value < INFEASIBLE_THRESHOLD_J) & (before < INFEASIBLE_THRESHOLD_J) & ~held
    return front_speed_correction(value, value - before, free, policy, args)


def _gap_innermost(shape: tuple[int, int, int], dtype) -> np.ndarray:
    """An (nd, nv, nvf) array stored gap-fastest: the sweeps walk the gap axis innermost, so
    their reads of V at neighbouring gaps are neighbours in memory (same values, same order
    of operations as a C-ordered table)."""
    nd, nv, nvf = shape
    return np.empty((nv, nvf, nd), dtype=dtype).transpose(2, 0, 1)


class _ResidualBar:
    """Progress of value iteration as the Bellman residual's way down (log scale) from the
    first greedy sweep's to the tolerance; the bar ends when the residual reaches it."""

    STEPS = 100

    def __init__(self, tolerance_J: float, disable: bool) -> None:
        self.tolerance_J = tolerance_J
        self.first_J: float | None = None
        self.bar = progress_bar(
            total=self.STEPS,
            desc=f"DP value iteration (to residual < {tolerance_J:g} J)",
            unit="%",
            disable=disable,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}{postfix}]",
        )

    def __enter__(self) -> _ResidualBar:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()

    def show(self, residual_J: float) -> None:
        self.bar.set_postfix(residual_J=f"{residual_J:.3g}", refresh=False)
        if self.first_J is None:
            self.first_J = max(residual_J, self.tolerance_J * 10.0)
        span = np.log(self.first_J / self.tolerance_J)
        done = np.log(self.first_J / max(residual_J, self.tolerance_J)) / span
        self.bar.update(max(0, round(self.STEPS * min(1.0, done)) - self.bar.n))


def _residual(new: np.ndarray, old: np.ndarray) -> float:
    """max |TV - V| over the states feasible in both."""
    both = (new < INFEASIBLE_THRESHOLD_J) & (old < INFEASIBLE_THRESHOLD_J)
    return float(np.max(np.abs(new - old)[both])) if both.any() else 0.0


@dataclass
class TimeIndexedSolution:
    """V_k(d, v) for k = 0..N (float32) and the optimal moves for k = 0..N-1."""

    value_J: np.ndarray  # (N+1, nd, nv)
    policy: np.ndarray  # (N, nd, nv) move index
    seconds: float
    state_action_evaluations: int


def backward_step(
    args: dict,
    value_next: np.ndarray,
    front_mps: tuple[float, float],
    dt_s: float,
    out_value: np.ndarray,
    out_policy: np.ndarray,
) -> np.ndarray:
    """V_k (nd, nv) from V_k+1 with the front car at ``front_mps`` (at k, at k + 1);
    ``args``: the grid's kernel arguments; the moves go to ``out_policy``."""
    front_dx = 0.5 * (float(front_mps[0]) + float(front_mps[1])) * dt_s
    kernels.time_step_sweep(
        value_next[:, :, None],
        front_dx=front_dx,
        **args,
        out_value=out_value,
        out_policy=out_policy,
    )
    return out_value.copy()


def backward_induction(
    grid: CarFollowingGrid,
    front_speed_mps: np.ndarray,
    terminal_J: np.ndarray,
    progress: bool = True,
) -> TimeIndexedSolution:
    """Finite-horizon DP with the front profile known (``front_speed_mps``: N+1 samples)."""
    args = {**grid.kernel_arguments(), "far_price": 0.0}  # the bound keeps the window hard
    n_steps = front_speed_mps.size - 1
    nd, nv = grid.gap.n, grid.speed.n
    values = np.empty((n_steps + 1, nd, nv), dtype=np.float32)
    policy = np.empty((n_steps, nd, nv), dtype=np.int16)
    infeasible = args["gap_points"][:, None] <= args["margin"][None, :]
    value = np.where(infeasible, INFEASIBLE_COST_J, np.minimum(terminal_J, INFEASIBLE_COST_J))
    values[n_steps] = value
    out_value, out_policy = np.empty((nd, nv)), np.empty((nd, nv), dtype=np.int64)
    start = time.perf_counter()
    for k in progress_bar(
        range(n_steps - 1, -1, -1), desc="oracle DP", unit="step", disable=not progress
    ):
        front = (front_speed_mps[k], front_speed_mps[k + 1])
        value = backward_step(args, value, front, grid.dt_s, out_value, out_policy)
        values[k], policy[k] = value, out_policy
    evaluations = n_steps * nd * nv * grid.moves.cost_J.shape[1]
    return TimeIndexedSolution(values, policy, time.perf_counter() - start, evaluations)
