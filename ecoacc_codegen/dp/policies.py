"""DP-Forward I and II (paper sections V-A-2, V-A-3): look-ahead on the value table.

Both see only what a car measures (gap, own speed, front speed now; DP-II also
the front speed one step before) and choose the next host speed from a set of
candidates, each charged with the controller model; the table gives the
cost-to-go at the continuous next state (trilinear interpolation). The chosen
speed becomes a net force (the simulator and the target split it optimally).

The search has a fixed cost: every reachable speed change on a coarse grid
(``forward*_speed_step_mps``), then a fine grid (``forward*_refine_step_mps``)
spanning one coarse step either side of the best (for DP-II: of the best pair).
The fine grid contains the coarse best, so the refinement never does worse; a
full fine grid costs 6-20 times as much for the same closed-loop efficiency.

- DP-I: ``min C(v, v+) + gamma E[V(d+, v+, v_f+)]``, the expectation under the
  table's own front-speed chain, tabulated beforehand (:mod:`.expected`): one lookup
  per candidate.
- DP-II: ``min C(v, v+) + gamma C(v+, v++) + gamma^2 V(d++, v++, v_f++)`` with the
  front speeds of the next two steps from ``[dp] front_predictor`` (:mod:`.front_predictor`;
  by default extrapolated linearly from the last two samples); receding horizon.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..config import Config
from ..model import Models
from ..simulation.policy import Action, Observation, command_for_speed
from .expected import ExpectedValueTable, expected_value_table
from .front_predictor import front_predictor, remember
from .grid import interp_trilinear
from .moves import (
    INFEASIBLE_COST_J,
    INFEASIBLE_THRESHOLD_J,
    StepCost,
    capped_value_J,
    fallback_next_speed_mps,
    gap_infeasible,
    measured_gap_m,
    priced_step_cost,
)
from .table import ValueTable


class _TableLookAhead:
    """What both DP-Forward policies share: the table, the model and the candidate speeds.

    ``looked_up`` is the table the look-ahead interpolates (V for DP-II, DP-I's expected
    cost-to-go for DP-I); an exported copy of it may replace :meth:`lookup`.
    """

    def __init__(
        self,
        table: ValueTable,
        models: Models,
        config: Config,
        speed_step_mps: float,
        refine_step_mps: float,
        looked_up: ValueTable | ExpectedValueTable | None = None,
    ) -> None:
        self.table, self.models, self.config = table, models, config
        self.looked_up = table if looked_up is None else looked_up
        self.lookup_gap_top_m = self.looked_up.gap.max  # the top of lookup's gap axis
        self.dt = config.simulation.time_step_s
        self.speed_max = config.constraints.speed_max_mps
        veh = models.vehicle
        f_bar = models.controller.fit.force_bar_N
        down = (veh.brake_force_max_N + f_bar) / veh.mass_kg * self.dt
        up = f_bar / veh.mass_kg * self.dt
        self.deltas = np.arange(-np.ceil(down), np.ceil(up) + 1e-9, speed_step_mps)
        self.fine_step_mps = refine_step_mps
        self.fine_offsets = refine_offsets(speed_step_mps, refine_step_mps)
        self.last_step_infeasible = False  # no candidate kept the state feasible (last act)

    def lookup(self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray) -> np.ndarray:
        """``looked_up`` at continuous states (trilinear, clamped at ``lookup_gap_top_m``; an
        exported table may replace it, and its top)."""
        table = self.looked_up
        return interp_trilinear(table.value_J, table.axes, gap_m, speed_mps, front_mps)

    def candidates(self, speed_mps: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(speed_mps)[..., None] + self.deltas, 0.0, self.speed_max)

    def refined(self, speed_mps: float) -> np.ndarray:
        """The fine grid around a coarse best speed."""
        return np.clip(speed_mps + self.fine_offsets, 0.0, self.speed_max)

    def fallback(self, d: float, v: float, vf: float) -> float:
        """The next speed when no candidate keeps every limit (:func:`.fallback_next_speed_mps`)."""
        obs = (d, v, vf)
        cand = self.candidates(v)
        return fallback_next_speed_mps(self.models, self.config.constraints, obs, cand, self.dt)

    def step_cost(self, v: np.ndarray, v_next: np.ndarray) -> StepCost:
        """The moves ``v -> v_next``, priced as the table's moves are (``[dp] energy``)."""
        c = self.config
        return priced_step_cost(self.models, v, v_next, self.dt, c.constraints, c.dp.energy)

    def gap_cost_J(self, gap_m: np.ndarray) -> np.ndarray:
        return self.config.dp.gap_weight_W_per_m * np.asarray(gap_m) * self.dt

    def value(self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray) -> np.ndarray:
        """V at continuous states; the infeasible cost outside the feasible set."""
        val = self.lookup(gap_m, speed_mps, front_mps)
        return capped_value_J(val, self.config.constraints, gap_m, speed_mps)

    def measured(self, obs: Observation, speed_max: float) -> tuple[float, float, float]:
        """(gap, speed, front speed) clipped to the table's domain (the gap only where the
        far limit is priced, at :func:`.measured_gap_max_m`)."""
        v = float(np.clip(obs.speed_mps, 0.0, speed_max))
        vf = float(np.clip(obs.front_speed_mps, 0.0, speed_max))
        return measured_gap_m(self.config.constraints, obs.gap_m), v, vf


class DpForward1Policy(_TableLookAhead):
    """One-step look-ahead with the expected cost-to-go under the front-speed chain."""

    name = "dp1"

    def __init__(self, table: ValueTable, models: Models, config: Config) -> None:
        dp = config.dp
        super().__init__(
            table,
            models,
            config,
            dp.forward_speed_step_mps,
            dp.forward_refine_step_mps,
            looked_up=expected_value_table(table, config),
        )

    def reset(self) -> None:
        """DP-I keeps no state."""

    def act(self, obs: Observation) -> Action:
        d, v, vf = self.measured(obs, self.speed_max)
        cand = self.candidates(v)
        q = self.costs(d, v, vf, cand)[0]
        self.last_step_infeasible = not np.min(q) < INFEASIBLE_THRESHOLD_J
        if self.last_step_infeasible:
            chosen = self.fallback(d, v, vf)
        else:
            fine = self.refined(float(cand[int(np.argmin(q))]))
            chosen = float(fine[np.argmin(self.costs(d, v, vf, fine)[0])])
        return command_for_speed(self.models, v, chosen, self.dt)

    def costs(
        self, d: float, v: float, vf: float, cand: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(Q of each candidate next speed, inf where the move is infeasible; feasible)."""
        move = self.step_cost(v, cand)
        # the gap after the step but for the front car's half of its next speed (in E)
        gap_m = d + 0.5 * vf * self.dt - move.host_dx_m
        expected = self.lookup(gap_m, cand, np.full(cand.shape, vf))
        # beyond E's gap axis every next gap is beyond gap_max: E grows by the far price
        price = self.config.constraints.gap_max_price_J_per_m
        expected = expected + price * np.maximum(gap_m - self.lookup_gap_top_m, 0.0)
        expected = np.minimum(expected, INFEASIBLE_COST_J)
        q = move.cost_J + self.gap_cost_J(d) + self.table.discount * expected
        return np.where(move.feasible, q, np.inf), move.feasible


class DpForward2Policy(_TableLookAhead):
    """Two-step look-ahead, the front speeds predicted (``[dp] front_predictor``, fitted on
    ``train_cycles``, by default the table's by name); the first move is applied."""

    name = "dp2"

    def __init__(
        self,
        table: ValueTable,
        models: Models,
        config: Config,
        train_cycles: Sequence[str] | None = None,
    ) -> None:
        dp = config.dp
        super().__init__(
            table, models, config, dp.forward2_speed_step_mps, dp.forward2_refine_step_mps
        )
        train = table.chain.cycles if train_cycles is None else train_cycles
        self.predictor = front_predictor(config, train, horizon_steps=2)
        self.front_history_mps: list[float] = []

    def reset(self) -> None:
        self.front_history_mps = []

    def act(self, obs: Observation) -> Action:
        d, v, vf = self.measured(obs, self.speed_max)
        front = self.front_path(obs, vf)
        first = self.candidates(v)  # (n1,)
        second = self.candidates(first)  # (n1, n2)
        q = self.pair_costs(d, v, front, first, second)[0]
        best_q = np.min(q, axis=1)
        self.last_step_infeasible = not np.min(best_q) < INFEASIBLE_THRESHOLD_J
        if self.last_step_infeasible:
            chosen = self.fallback(d, v, vf)
        else:
            best_first = int(np.argmin(best_q))
            chosen = float(first[best_first])
            best_second = float(second[best_first, np.argmin(q[best_first])])
            fine_first = self.refined(chosen)
            fine_second = np.broadcast_to(
                self.refined(best_second), (fine_first.size, self.fine_offsets.size)
            )
            fine_q = self.pair_costs(d, v, front, fine_first, fine_second)[0]
            chosen = float(fine_first[np.argmin(np.min(fine_q, axis=1))])
        return command_for_speed(self.models, v, chosen, self.dt)

    def front_path(self, obs: Observation, vf: float) -> tuple[float, float, float]:
        """The front speed now and its prediction 1 and 2 steps ahead (``vf``: measured,
        clipped); remembers ``vf``."""
        self.front_history_mps = remember(self.front_history_mps, vf, self.predictor)
        vf0, vf1, vf2 = self.predictor.predict(self.front_history_mps, self.speed_max)
        return float(vf0), float(vf1), float(vf2)

    def pair_costs(
        self,
        d: float,
        v: float,
        front: tuple[float, float, float],
        first: np.ndarray,
        second: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(Q of each pair first (n1,), second (n1, n2), inf where a move is infeasible;
        whether each first move is feasible)."""
        vf, vf1, vf2 = front
        gamma, dt = self.table.discount, self.dt
        move1 = self.step_cost(v, first)
        d1 = d + 0.5 * (vf + vf1) * dt - move1.host_dx_m
        move2 = self.step_cost(first[:, None], second)
        d2 = d1[:, None] + 0.5 * (vf1 + vf2) * dt - move2.host_dx_m
        val = self.value(d2, second, np.full(d2.shape, vf2))
        q = (
            move1.cost_J[:, None]
            + self.gap_cost_J(d)
            + gamma * (move2.cost_J + self.gap_cost_J(d1)[:, None])
            + gamma**2 * val
        )
        step1_bad = gap_infeasible(self.config.constraints, d1, first, far_priced=True)
        q = np.where(step1_bad[:, None], INFEASIBLE_COST_J, q)
        return np.where(move1.feasible[:, None] & move2.feasible, q, np.inf), move1.feasible


#: The DP-Forward policies by name (the exporter, its golden data and its closed-loop check).
FORWARD_POLICIES: dict[str, type[DpForward1Policy] | type[DpForward2Policy]] = {
    "dp1": DpForward1Policy,
    "dp2": DpForward2Policy,
}


def refine_offsets(coarse_step_mps: float, fine_step_mps: float) -> np.ndarray:
    """Speed offsets of the fine grid: one coarse step either side of 0, ``min + i * step``
    (as the C computes them)."""
    half = round(coarse_step_mps / fine_step_mps)
    return -half * fine_step_mps + np.arange(2 * half + 1) * fine_step_mps
