"""ADP-Forward (paper section V-B): N-step look-ahead with the value network as cost-to-go.

The host chooses its next N speeds (continuous); each step is charged with the
controller model, the front speeds come from ``[dp] front_predictor`` (by default
extrapolated linearly from the last two samples), the network gives the cost-to-go
after N steps, and the first speed is applied (receding horizon). The optimiser has a
bounded, known cost: a coarse-to-fine grid search. Level 0 tries ``search_points`` speed changes per
step spanning every reachable change that keeps the speed within [0, max]
(``points**N`` sequences); each of the next
``search_levels - 1`` levels halves the cell and tries the best speed and half a
cell either side of it, per step (``3**N`` sequences, of which the centre is the level
before's best, its cost known): exactly ``points**N + (levels - 1) * (3**N - 1)`` network
evaluations per control step. (The
optimum lies within one cell of a grid's best where the cost is unimodal there,
so three points per step at half a cell keep it bracketed: 9 sequences per
halving, where a 5 x 5 grid over the two cells around the best takes 25.)
The end state must pass the network's feasibility test, and every state of the
sequence a closed-form one (the host can still stop behind a braking front
car), so a poorly trained network cannot steer into a collision: checking the
end state only let a precise search plan "speed up now, brake in the last
step" at every step and tailgate.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from ..config import Config
from ..dp.front_predictor import front_predictor, remember
from ..dp.moves import (
    INFEASIBLE_COST_J,
    far_price_J,
    gap_infeasible,
    measured_gap_m,
    on_far_side,
    regain_next_speed_mps,
    step_cost,
)
from ..model import Models
from ..simulation.comfort import accel_limit_mps2, decel_limits_mps2
from ..simulation.policy import Action, Observation, command_for_speed
from .kernel import pack_model, pack_network, sequence_costs
from .onnx_model import OnnxValueFunction


class AdpForwardPolicy:
    """Receding-horizon N-step look-ahead on the ONNX value network."""

    name = "adp"

    def __init__(
        self,
        value_fn: OnnxValueFunction,
        models: Models,
        config: Config,
        compiled: bool = True,
        train_cycles: Sequence[str] | None = None,
    ) -> None:
        self.value_fn, self.models, self.config = value_fn, models, config
        self.dt = config.simulation.time_step_s
        self.speed_max = config.constraints.speed_max_mps
        self.discount = float(value_fn.metadata.get("discount", config.dp.discount))
        self.steps = config.adp.horizon_steps
        self.points = config.adp.search_points
        self.levels = config.adp.search_levels
        veh, c = models.vehicle, config.constraints
        f_bar = models.controller.fit.force_bar_N
        # level 0 spans the car's force range within the profile's comfort limits
        full_down_mps2 = (veh.brake_force_max_N + f_bar) / veh.mass_kg
        decel_mps2, decel_low_speed_mps2 = decel_limits_mps2(c)
        self.max_down_mps = min(full_down_mps2, decel_mps2) * self.dt
        self.max_down_low_speed_mps = min(full_down_mps2, decel_low_speed_mps2) * self.dt
        self.max_up_mps = min(f_bar / veh.mass_kg, accel_limit_mps2(c)) * self.dt
        # the fitted front predictors are fitted on the network's training cycles
        train = config.dp.train_cycles if train_cycles is None else train_cycles
        self.predictor = front_predictor(config, train, self.steps)
        self.front_history_mps: list[float] = []
        self.last_step_infeasible = False  # no feasible sequence at the last act
        self._discount_pow = np.array([self.discount**k for k in range(self.steps + 1)])
        # the exported network takes the compiled path (adp/kernel.py) unless told otherwise;
        # any other cost-to-go callable (a table, a float64 network) the numpy one
        self._compiled = (
            (pack_model(models, config), pack_network(value_fn.layers))
            if compiled and isinstance(value_fn, OnnxValueFunction)
            else None
        )

    @property
    def sequences_per_step(self) -> int:
        """Network evaluations per control step (the optimiser's fixed cost): each refining
        level's centre is the level before's best, its cost known."""
        return self.points**self.steps + (self.levels - 1) * (3**self.steps - 1)

    def reset(self) -> None:
        self.front_history_mps = []

    def act(self, obs: Observation) -> Action:
        v = float(np.clip(obs.speed_mps, 0.0, self.speed_max))
        vf = float(np.clip(obs.front_speed_mps, 0.0, self.speed_max))
        self.front_history_mps = remember(self.front_history_mps, vf, self.predictor)
        front = self.predictor.predict(self.front_history_mps, self.speed_max)
        gap_m = measured_gap_m(self.config.constraints, obs.gap_m)
        chosen = float(self.optimise(gap_m, v, front)[0])
        constraints = self.config.constraints
        if self.last_step_infeasible and on_far_side(constraints, gap_m, v):
            chosen = regain_next_speed_mps(constraints, v, vf, self.dt)  # never brake for the gap
        return command_for_speed(self.models, v, chosen, self.dt)

    def optimise(self, gap_m: float, speed_mps: float, front_mps: np.ndarray) -> np.ndarray:
        """The best sequence of N next speeds by coarse-to-fine search."""
        offsets = self.level0_offsets(speed_mps)
        sequences = np.clip(
            speed_mps + np.cumsum(_product(offsets, self.steps), axis=1), 0.0, self.speed_max
        )
        cell = offsets[1] - offsets[0]
        best, cost = self._best(gap_m, speed_mps, front_mps, sequences)
        centre = (3**self.steps - 1) // 2  # (0.0, ..., 0.0) in itertools.product order
        for _ in range(1, self.levels):
            cell = cell / 2.0
            around = np.array([-cell, 0.0, cell])
            grids = [np.clip(best[k] + around, 0.0, self.speed_max) for k in range(self.steps)]
            sequences = np.array(list(itertools.product(*grids)))
            best, cost = self._best(gap_m, speed_mps, front_mps, sequences, (centre, cost))
        self.last_step_infeasible = not cost < INFEASIBLE_COST_J
        return best

    def level0_offsets(self, speed_mps: float) -> np.ndarray:
        """Level 0's speed changes: ``search_points`` spanning the changes that the car's
        forces and the profile's comfort limits allow and that keep the speed within
        [0, speed_max] (from a standstill, braking is no candidate: spread over the whole
        force range, three of five points would all mean 0 m/s; a change beyond the comfort
        limits is infeasible, and five points over the force range left one or two feasible)."""
        low_speed = speed_mps < self.config.constraints.low_speed_mps
        down = self.max_down_low_speed_mps if low_speed else self.max_down_mps
        low = max(-down, -speed_mps)
        high = min(self.max_up_mps, self.speed_max - speed_mps)
        return np.linspace(low, high, self.points)

    def sequence_cost(
        self, gap_m: float, speed_mps: float, front_mps: np.ndarray, sequences: np.ndarray
    ) -> np.ndarray:
        """Look-ahead cost of each sequence of speeds (M, N); the infeasible cost if any step is."""
        if self._compiled is None:
            return self.numpy_sequence_cost(gap_m, speed_mps, front_mps, sequences)
        params, net = self._compiled
        return sequence_costs(
            float(gap_m),
            float(speed_mps),
            np.asarray(front_mps, dtype=float),
            np.ascontiguousarray(sequences, dtype=float),
            self._discount_pow,
            params,
            net.layers,
            net.weights,
            net.biases,
            net.width,
        )

    def numpy_sequence_cost(
        self, gap_m: float, speed_mps: float, front_mps: np.ndarray, sequences: np.ndarray
    ) -> np.ndarray:
        """:meth:`sequence_cost` in numpy with ``value_fn`` called once per batch (the
        reference the compiled path is held to, and the path of any other cost-to-go)."""
        gamma, dt, constraints = self.discount, self.dt, self.config.constraints
        weight = self.config.dp.gap_weight_W_per_m * dt
        total = np.full(len(sequences), weight * gap_m)
        feasible = np.ones(len(sequences), dtype=bool)
        gap = np.full(len(sequences), gap_m)
        previous = np.full(len(sequences), speed_mps)
        for k in range(self.steps):
            move = step_cost(self.models, previous, sequences[:, k], dt, constraints)
            gap = gap + 0.5 * (front_mps[k] + front_mps[k + 1]) * dt - move.host_dx_m
            feasible &= (
                move.feasible
                & ~gap_infeasible(constraints, gap, sequences[:, k], far_priced=True)
                & self.can_stop_behind(gap, sequences[:, k], front_mps[k + 1])
            )
            total += gamma**k * move.cost_J + (
                gamma ** (k + 1) * weight * gap if k < self.steps - 1 else 0.0
            )
            previous = sequences[:, k]
        # the network's axes end at gap_max_m: beyond it (a priced far limit) the value
        # there plus the price, as the DP controllers take the table's
        inside = np.minimum(gap, constraints.gap_max_m)
        value, logit = self.value_fn(inside, previous, np.full(len(sequences), front_mps[-1]))
        feasible &= logit > 0.0
        end_J = value + far_price_J(constraints, gap)
        return np.where(feasible, total + gamma**self.steps * end_J, INFEASIBLE_COST_J)

    def can_stop_behind(
        self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: float
    ) -> np.ndarray:
        """Closed-form safety check of a planned state, independent of the learned one.

        If the front car brakes at ``safety_front_decel_mps2`` now, the host, reacting one
        control step later and then braking at ``safety_host_decel_mps2``, still stops
        outside the safety margin (a responsibility-sensitive-safety style rule).
        """
        adp, c = self.config.adp, self.config.constraints
        stopping = (
            gap_m
            + front_mps**2 / (2.0 * adp.safety_front_decel_mps2)
            - speed_mps * self.dt
            - speed_mps**2 / (2.0 * adp.safety_host_decel_mps2)
        )
        return stopping > c.standstill_gap_m

    def _best(
        self,
        gap_m: float,
        speed_mps: float,
        front_mps: np.ndarray,
        sequences: np.ndarray,
        known: tuple[int, float] | None = None,
    ) -> tuple[np.ndarray, float]:
        """The best sequence and its cost (``known``: the row whose cost is already known,
        and that cost: it is not evaluated again)."""
        if known is None:
            cost = self.sequence_cost(gap_m, speed_mps, front_mps, sequences)
        else:
            row, row_cost = known
            rest = np.delete(sequences, row, axis=0)
            cost = np.insert(self.sequence_cost(gap_m, speed_mps, front_mps, rest), row, row_cost)
        i = int(np.argmin(cost))
        if cost[i] >= INFEASIBLE_COST_J:  # nothing feasible: brake hardest, keep the most gap
            i = int(np.argmin(sequences[:, 0]))
        return sequences[i], float(cost[i])


def _product(values: np.ndarray, repeat: int) -> np.ndarray:
    return np.array(list(itertools.product(values, repeat=repeat)))
