"""Stage cost of one control step, with the input given as the next host speed.

DP here chooses the next speed ``v+`` rather than a force: with the mean-speed
rule the net force that reaches ``v+`` is exact
(:func:`~ecoacc_codegen.model.expressions.net_force_for_speed_N`), so the host
speed stays on the grid and only the gap needs interpolation. The force is
split optimally (F_m, F_b) and charged with the controller model P_mot at the
mean speed. A move is infeasible when the force exceeds the controller model's
limits at the mean speed, ``v+`` leaves [0, v_max], or the acceleration leaves the
profile's comfort limits (:func:`~ecoacc_codegen.simulation.comfort.comfort_feasible`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import ConstraintsConfig
from ..model import Models
from ..model import expressions as ex
from ..simulation.comfort import (
    accel_limit_mps2,
    comfort_feasible,
    gap_margin_m,
    without_comfort,
)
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
    models: Models,
    v: np.ndarray,
    v_next: np.ndarray,
    dt_s: float,
    constraints: ConstraintsConfig,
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
        & (v_next <= constraints.speed_max_mps + 1e-9)
        & comfort_feasible(constraints, v, v_next, dt_s)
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


def priced_step_cost(
    models: Models,
    v: np.ndarray,
    v_next: np.ndarray,
    dt_s: float,
    constraints: ConstraintsConfig,
    energy: str = "controller",
) -> StepCost:
    """:func:`step_cost`, its energy priced as ``energy`` says (``[dp] energy``, ``[oracle]
    energy``): ``controller``, the controller model's; ``plant``, the plant's battery energy
    of the same motor force at the step's mean speed, as the closed loop charges it
    (nothing standing still)."""
    move = step_cost(models, v, v_next, dt_s, constraints)
    if energy == "controller":
        return move
    v, v_next = np.broadcast_arrays(np.asarray(v, float), np.asarray(v_next, float))
    moving = (v > 0.0) | (v_next > 0.0)
    power_W = models.plant.electric_power_W(0.5 * (v + v_next), move.motor_force_N)
    cost_J = np.where(moving, power_W * dt_s, 0.0)
    return replace(move, cost_J=np.where(move.feasible, cost_J, INFEASIBLE_COST_J))


@dataclass(frozen=True)
class GridMoves:
    """Every move of the DP from grid speed ``j``: to ``next_speed_mps[j, m]``.

    The first columns go to grid speeds (``j + offsets[m]``); the last two go to the
    fastest and to the slowest next speed the controller model's limits allow from
    ``j`` (full throttle, full brake), which lie between grid speeds: their value is
    interpolated along the speed axis. Without them a car whose acceleration at
    speed is below one speed step per control step could never speed up there.
    """

    offsets: np.ndarray  # (m_grid,) index changes of the grid moves, ascending
    next_index: np.ndarray  # (n, m) grid index at or below the next speed
    next_weight: np.ndarray  # (n, m) weight of next_index + 1 (0 for a grid speed)
    next_speed_mps: np.ndarray  # (n, m)
    cost_J: np.ndarray  # (n, m)
    feasible: np.ndarray  # (n, m)
    host_dx_m: np.ndarray  # (n, m)


#: Bisection steps for the extreme next speeds (far below the grid's resolution).
EXTREME_SPEED_BISECTIONS = 60


def grid_moves(
    models: Models,
    axis: UniformAxis,
    dt_s: float,
    constraints: ConstraintsConfig,
    full_throttle: bool = True,
    energy: str = "controller",
) -> GridMoves:
    """The grid moves feasible from at least one speed, then (``full_throttle``) full
    throttle and full brake between grid speeds, priced as ``energy`` says
    (:func:`priced_step_cost`)."""
    j = np.arange(axis.n)
    all_offsets = np.arange(-(axis.n - 1), axis.n)
    target = j[:, None] + all_offsets[None, :]
    inside = (target >= 0) & (target < axis.n)
    target_speed = axis.min + axis.step * np.clip(target, 0, axis.n - 1)
    grid_cost = step_cost(models, axis.points[:, None], target_speed, dt_s, constraints)
    used = (grid_cost.feasible & inside).any(axis=0)
    extremes = extreme_next_speeds(models, axis.points, dt_s, constraints) if full_throttle else ()
    next_speed = np.concatenate([target_speed[:, used], *(x[:, None] for x in extremes)], axis=1)
    index, weight = axis.locate(next_speed)
    on_next_node = weight >= 1.0 - 1e-12  # a grid speed, or the top of the axis
    index = np.where(on_next_node, index + 1, index)
    weight = np.where(on_next_node, 0.0, weight)
    cost = priced_step_cost(models, axis.points[:, None], next_speed, dt_s, constraints, energy)
    feasible = cost.feasible & np.concatenate(
        [inside[:, used], np.ones((axis.n, len(extremes)), dtype=bool)], axis=1
    )
    return GridMoves(
        offsets=all_offsets[used],
        next_index=index.astype(np.int64),
        next_weight=weight,
        next_speed_mps=next_speed,
        cost_J=np.where(feasible, cost.cost_J, INFEASIBLE_COST_J),
        feasible=feasible,
        host_dx_m=cost.host_dx_m,
    )


def extreme_next_speeds(
    models: Models, speed_mps: np.ndarray, dt_s: float, constraints: ConstraintsConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(fastest, slowest) next speed the model's force limits and the comfort limits allow
    from each speed."""
    v = np.asarray(speed_mps, float)

    def feasible(v_next: np.ndarray) -> np.ndarray:
        return step_cost(models, v, v_next, dt_s, constraints).feasible

    fastest = _bisect(feasible, v, np.full_like(v, constraints.speed_max_mps))
    slowest = _bisect(feasible, v, np.zeros_like(v))
    return fastest, slowest


def _bisect(feasible, inside: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """Per element, the feasible point nearest ``outside`` on the way from ``inside``
    (feasible) to ``outside`` (``outside`` itself where it is feasible)."""
    good = np.where(feasible(outside), outside, inside)
    bad = outside.copy()
    for _ in range(EXTREME_SPEED_BISECTIONS):
        mid = 0.5 * (good + bad)
        ok = feasible(mid)
        good, bad = np.where(ok, mid, good), np.where(ok, bad, mid)
    return good


def gap_infeasible(
    constraints: ConstraintsConfig,
    gap_m: np.ndarray,
    speed_mps: np.ndarray,
    far_priced: bool = False,
) -> np.ndarray:
    """Collision (or inside the safety margin), or farther than gap_max (unless
    ``far_priced`` and the profile prices the far limit: ``gap_max_price_J_per_m``)."""
    beyond = np.asarray(gap_m) > constraints.gap_max_m
    if far_priced and constraints.gap_max_price_J_per_m > 0.0:
        beyond = np.zeros_like(beyond)
    return (gap_m <= gap_margin_m(constraints, speed_mps)) | beyond


def far_price_J(constraints: ConstraintsConfig, gap_m: np.ndarray) -> np.ndarray:
    """The far limit's price of a gap: ``gap_max_price_J_per_m`` per metre beyond gap_max_m."""
    beyond_m = np.maximum(np.asarray(gap_m, dtype=float) - constraints.gap_max_m, 0.0)
    return constraints.gap_max_price_J_per_m * beyond_m


#: With a priced far limit the controllers take measured gaps up to this many times gap_max_m
#: (larger ones are clamped there, as the exported C's input sanitiser does).
FAR_INPUT_SPAN = 2.0


def measured_gap_max_m(constraints: ConstraintsConfig) -> float:
    """The largest measured gap a DP controller takes as it is: gap_max_m, or with a priced
    far limit :data:`FAR_INPUT_SPAN` times it (beyond the window the table steers back)."""
    if constraints.gap_max_price_J_per_m > 0.0:
        return FAR_INPUT_SPAN * constraints.gap_max_m
    return constraints.gap_max_m


def measured_gap_m(constraints: ConstraintsConfig, gap_m: float) -> float:
    """A measured gap as the look-ahead controllers take it: clamped at
    :func:`measured_gap_max_m` where the far limit is priced (as the exported C's input
    sanitiser does), else as measured."""
    if constraints.gap_max_price_J_per_m > 0.0:
        return min(float(gap_m), measured_gap_max_m(constraints))
    return float(gap_m)


def capped_value_J(
    value_J: np.ndarray, constraints: ConstraintsConfig, gap_m: np.ndarray, speed_mps: np.ndarray
) -> np.ndarray:
    """Interpolated values (clamped at the grid, so V at gap_max beyond it) plus the far
    price, with the infeasible cost outside the feasible set (and as a cap)."""
    bad = gap_infeasible(constraints, gap_m, speed_mps, far_priced=True)
    priced = np.asarray(value_J) + far_price_J(constraints, gap_m)
    return np.where(bad, INFEASIBLE_COST_J, np.minimum(priced, INFEASIBLE_COST_J))


#: The far-side fallback's acceleration towards the front car's speed (at most the profile's
#: comfort acceleration).
REGAIN_ACCEL_MPS2 = 1.0


def on_far_side(constraints: ConstraintsConfig, gap_m: float, speed_mps: float) -> bool:
    """Whether a state lies in the far half of its gap window, between the safety margin
    and ``gap_max_m``: a limit passed there is the largest gap, never a reason to brake."""
    near_m = float(gap_margin_m(constraints, speed_mps))
    return gap_m > 0.5 * (near_m + constraints.gap_max_m)


def regain_next_speed_mps(
    constraints: ConstraintsConfig, speed_mps: float, front_mps: float, dt_s: float
) -> float:
    """The far side's fallback: hold the speed, or speed up towards the front car's at
    :data:`REGAIN_ACCEL_MPS2` (at most the comfort acceleration); never brake for the gap."""
    if speed_mps >= front_mps:
        return speed_mps
    accel = regain_accel_mps2(constraints)
    return min(min(front_mps, speed_mps + accel * dt_s), constraints.speed_max_mps)


def regain_accel_mps2(constraints: ConstraintsConfig) -> float:
    """:data:`REGAIN_ACCEL_MPS2`, at most the profile's comfort acceleration."""
    return min(REGAIN_ACCEL_MPS2, accel_limit_mps2(constraints))


def fallback_next_speed_mps(
    models: Models,
    constraints: ConstraintsConfig,
    obs: tuple[float, float, float],
    candidates_mps: np.ndarray,
    dt_s: float,
) -> float:
    """The next speed when no candidate keeps every limit, by which limit is at stake.

    ``obs`` is (gap, speed, front speed). On the far side of the window
    (:func:`on_far_side`) :func:`regain_next_speed_mps`; on the near side the host brakes
    hardest: the slowest of the (ascending) candidates that the car's own force limits
    allow, beyond the comfort limits.
    """
    gap_m, speed_mps, front_mps = obs
    if on_far_side(constraints, gap_m, speed_mps):
        return regain_next_speed_mps(constraints, speed_mps, front_mps, dt_s)
    car = step_cost(models, speed_mps, candidates_mps, dt_s, without_comfort(constraints))
    return float(candidates_mps[int(np.argmax(car.feasible))])  # the first if none is


def choose_candidate(q: np.ndarray, feasible: np.ndarray) -> int:
    """The cheapest candidate; if every one leads out of the feasible set, the slowest one.

    (Candidates are sorted by speed: the slowest brakes hardest and keeps the most gap.)
    """
    best = int(np.argmin(q))
    if q[best] < INFEASIBLE_THRESHOLD_J:
        return best
    return int(np.argmax(feasible)) if feasible.any() else 0
