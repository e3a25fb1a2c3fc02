"""Oracle DP (beyond the paper): time-indexed DP with the whole front profile known.

It gives the best efficiency the controller model allows on one cycle: the
bound every deployable controller is measured against. Terminal condition by
protocol: ``paper``, the gap is free at the end of the cycle (within the
constraints); ``trip``, the front car stays parked after the cycle (braking to rest
first where the trace ends in motion) and the host must be at rest within
``trip_stop_gap_m`` of it by ``oracle.trip_extra_s``.
In closed loop the oracle re-optimises one step at the actual state against
V_k+1, so plant-side deviations do not accumulate.

``[oracle] energy`` says what a move costs: the paper's controller model, as the DP
controllers price it, or the plant's motor map at the step's mean speed, as the closed loop
is charged (:func:`oracle_step_cost`). The controller model's power vanishes with the speed
while the motor map's losses do not, so an oracle priced by the model may creep where the
plant charges the creep at a low efficiency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..model import Models
from ..simulation.policy import Action, Observation, command_for_speed
from ..simulation.simulator import front_profile
from .engine import CarFollowingGrid, TimeIndexedSolution, backward_induction
from .grid import UniformAxis
from .moves import (
    INFEASIBLE_COST_J,
    GridMoves,
    StepCost,
    choose_candidate,
    gap_infeasible,
    grid_moves,
    priced_step_cost,
)


@dataclass
class OracleSolution:
    """V_k(d, v) over the extended front profile of one cycle."""

    gap: UniformAxis
    speed: UniformAxis
    front_speed_mps: np.ndarray  # (N+1,) the profile the DP saw
    start_time_s: float
    solution: TimeIndexedSolution


def oracle_profile(cycle: DriveCycle, config: Config, protocol: str) -> np.ndarray:
    """The front speed at every step (the simulator's front profile); after a trip cycle
    parked until ``trip_extra_s`` after the trace's end (at least until it is parked)."""
    dt = config.simulation.time_step_s
    speed = front_profile(cycle, config, protocol).speed_mps
    if protocol == "trip":
        n_trace = cycle.resample(dt).speed_mps.size
        extra = int(np.ceil(config.oracle.trip_extra_s / dt))
        speed = np.concatenate([speed, np.zeros(max(n_trace + extra - speed.size, 0))])
    return speed


def oracle_step_cost(models: Models, config: Config, v: np.ndarray, v_next: np.ndarray) -> StepCost:
    """The oracle's moves ``v -> v_next``, priced as ``[oracle] energy`` says."""
    dt = config.simulation.time_step_s
    return priced_step_cost(models, v, v_next, dt, config.constraints, config.oracle.energy)


def _oracle_moves(models: Models, config: Config, speed: UniformAxis) -> GridMoves:
    """The DP's grid moves on the oracle's speed axis, priced as ``[oracle] energy`` says."""
    dt, c = config.simulation.time_step_s, config.constraints
    return grid_moves(models, speed, dt, c, config.dp.full_throttle_moves, config.oracle.energy)


def solve_oracle(
    cycle: DriveCycle, models: Models, config: Config, protocol: str, progress: bool = True
) -> OracleSolution:
    """Backward induction over the cycle with the protocol's terminal condition."""
    dt = config.simulation.time_step_s
    gap = UniformAxis.spanning(0.0, config.constraints.gap_max_m, config.oracle.gap_step_m)
    speed = UniformAxis.spanning(
        0.0, config.constraints.speed_max_mps, config.oracle.speed_step_mps
    )
    moves = _oracle_moves(models, config, speed)
    grid = CarFollowingGrid(gap, speed, moves, config.constraints, dt)
    terminal = np.zeros((gap.n, speed.n))
    if protocol == "trip":
        at_rest_near = (speed.points[None, :] == 0.0) & (
            gap.points[:, None] <= config.simulation.trip_stop_gap_m
        )
        terminal = np.where(at_rest_near, 0.0, INFEASIBLE_COST_J)
    profile = oracle_profile(cycle, config, protocol)
    solution = backward_induction(grid, profile, terminal, progress=progress)
    start = float(cycle.resample(dt).time_s[0])
    return OracleSolution(gap, speed, profile, start, solution)


class OraclePolicy:
    """Follows the oracle's value function: one-step re-optimisation at the actual state."""

    name = "oracle"

    def __init__(self, oracle: OracleSolution, models: Models, config: Config) -> None:
        self.oracle, self.models, self.config = oracle, models, config
        self.dt = config.simulation.time_step_s

    def reset(self) -> None:
        """The oracle's only state is the time index, read from the observation."""

    def act(self, obs: Observation) -> Action:
        o = self.oracle
        k = round((obs.time_s - o.start_time_s) / self.dt)
        v = float(np.clip(obs.speed_mps, 0.0, o.speed.max))
        if k >= o.front_speed_mps.size - 1:
            return command_for_speed(self.models, v, 0.0, self.dt)
        cand = o.speed.points
        move = oracle_step_cost(self.models, self.config, v, cand)
        front_dx = 0.5 * (o.front_speed_mps[k] + o.front_speed_mps[k + 1]) * self.dt
        d_next = obs.gap_m + front_dx - move.host_dx_m
        idx, w = o.gap.locate(d_next)
        table = o.solution.value_J[k + 1]
        cols = np.arange(cand.size)
        val = (1.0 - w) * table[idx, cols] + w * table[idx + 1, cols]
        val = np.where(
            gap_infeasible(self.config.constraints, d_next, cand), INFEASIBLE_COST_J, val
        )
        q = np.where(move.feasible, move.cost_J + val, np.inf)
        return command_for_speed(
            self.models, v, float(cand[choose_candidate(q, move.feasible)]), self.dt
        )
