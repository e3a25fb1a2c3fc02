"""Stage cost of one control step, with the input given as the next host speed.

DP here chooses the next speed ``v+`` rather than a force: with the mean-speed
rule the net force that reaches ``v+`` is exact
(:func:`~ecoacc_codegen.model.expressions.net_force_for_speed_N`), so the host
speed stays on the grid and only the gap needs interpolation. The force is
split optimally (F_m, F_b) and charged with the controller model P_mot at the
mean speed. A move is infeasible when the force exceeds the controller model's
limits at the mean speed, or ``v+`` leaves [0, v_max].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import ConstraintsConfig
from ..model import Models
from ..model import expressions as ex
from .grid import UniformAxis

#: The cost given to infeasible states and moves (J). Values at or above half of it are
#: "infeasible" (collision, gap > gap_max, no admissible input).
INFEASIBLE_COST_J = 1e9
INFEASIBLE_THRESHOLD_J = 0.5 * INFEASIBLE_COST_J


@dataclass(frozen=True)
class StepCost:
    """Cost and forces of moves from speed ``v`` to ``v+`` (arrays of one shape)."""

    cost_J: np.ndarray  # INFEASIBLE_COST_J where infeasible
    feasible: np.ndarray
    motor_force_N: np.ndarray
    brake_force_N: np.ndarray
    host_dx_m: np.ndarray  # distance travelled in the step


def step_cost(
    models: Models, v: np.ndarray, v_next: np.ndarray, dt_s: float, speed_max_mps: float
) -> StepCost:
    """Controller-model energy of every move ``v -> v_next`` (vectorised)."""
    v, v_next = np.broadcast_arrays(np.asarray(v, float), np.asarray(v_next, float))
    ctrl = models.controller
    v_mean = 0.5 * (v + v_next)
    force = ex.net_force_for_speed_N(v, v_next, models.vehicle, dt_s)
    at_rest = (v <= 0.0) & (v_next <= 0.0)
    force = np.where(at_rest, 0.0, force)  # standing still: no force, nothing charged
    low = ctrl.force_min_N(v_mean) - models.vehicle.brake_force_max_N
    feasible = (
        (force <= ctrl.force_max_N(v_mean) + 1e-9)
        & (force >= low - 1e-9)
        & (v_next >= 0.0)
        & (v_next <= speed_max_mps + 1e-9)
    )
    motor, brake = ctrl.split(v_mean, force)
    cost = ctrl.motor_power_W(v_mean, motor) * dt_s
    return StepCost(
        cost_J=np.where(feasible, cost, INFEASIBLE_COST_J),
        feasible=feasible,
        motor_force_N=motor,
        brake_force_N=brake,
        host_dx_m=v_mean * dt_s,
    )


@dataclass(frozen=True)
class GridMoves:
    """Every feasible move on a speed grid: from index j to j + offsets[m]."""

    offsets: np.ndarray  # (m,) index changes, ascending
    cost_J: np.ndarray  # (n, m)
    feasible: np.ndarray  # (n, m)
    host_dx_m: np.ndarray  # (n, m)


def grid_moves(models: Models, axis: UniformAxis, dt_s: float, speed_max_mps: float) -> GridMoves:
    """Tabulate the moves between grid speeds that are feasible from at least one speed."""
    j = np.arange(axis.n)
    all_offsets = np.arange(-(axis.n - 1), axis.n)
    target = j[:, None] + all_offsets[None, :]
    inside = (target >= 0) & (target < axis.n)
    cost = step_cost(
        models, axis.points[:, None], axis.min + axis.step * target, dt_s, speed_max_mps
    )
    feasible = cost.feasible & inside
    used = feasible.any(axis=0)
    return GridMoves(
        offsets=all_offsets[used],
        cost_J=np.where(feasible, cost.cost_J, INFEASIBLE_COST_J)[:, used],
        feasible=feasible[:, used],
        host_dx_m=cost.host_dx_m[:, used],
    )


def gap_margin_m(constraints: ConstraintsConfig, speed_mps: np.ndarray) -> np.ndarray:
    """The gap a state must exceed: ``d0 + t_h v`` (the paper's d > 0 when both are 0)."""
    return constraints.standstill_gap_m + constraints.time_gap_s * np.asarray(speed_mps)


def gap_infeasible(
    constraints: ConstraintsConfig, gap_m: np.ndarray, speed_mps: np.ndarray
) -> np.ndarray:
    """Collision (or inside the safety margin), or farther than gap_max."""
    return (gap_m <= gap_margin_m(constraints, speed_mps)) | (gap_m > constraints.gap_max_m)


def capped_value_J(
    value_J: np.ndarray, constraints: ConstraintsConfig, gap_m: np.ndarray, speed_mps: np.ndarray
) -> np.ndarray:
    """Interpolated values with the infeasible cost outside the feasible set (and as a cap)."""
    bad = gap_infeasible(constraints, gap_m, speed_mps)
    return np.where(bad, INFEASIBLE_COST_J, np.minimum(value_J, INFEASIBLE_COST_J))


def choose_candidate(q: np.ndarray, feasible: np.ndarray) -> int:
    """The cheapest candidate; if every one leads out of the feasible set, the slowest one.

    (Candidates are sorted by speed: the slowest brakes hardest and keeps the most gap.)
    """
    best = int(np.argmin(q))
    if q[best] < INFEASIBLE_THRESHOLD_J:
        return best
    return int(np.argmax(feasible)) if feasible.any() else 0
