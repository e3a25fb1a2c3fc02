"""DP with a V2V preview: the front car's speeds known for the next H steps (not deployable
without a link that sends them).

Each step solves the time-indexed problem of the next ``horizon_steps`` steps on the value
table's (gap, speed) grid by backward induction (the oracle's kernel), with the front
speeds of the preview and the value table at the preview's last front speed as the terminal
cost, and re-optimises the first move at the measured state over DP-II's candidate speeds
(coarse, then fine). One step of preview is DP-I with the front car's next speed known
instead of its chain; the longer the preview, the closer to the oracle. The costs inside the
horizon are not discounted (the table's discount, 0.999 a step, changes them by at most a
few per cent over a preview of 30 s).
"""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..model import Models
from ..simulation.policy import Action, Observation, command_for_speed
from ..simulation.simulator import front_speeds
from .engine import CarFollowingGrid, backward_step
from .front_predictor import FrontSpeedPredictor, remember
from .moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J, capped_value_J, grid_moves
from .policies import _TableLookAhead
from .table import ValueTable


class DpPreviewPolicy(_TableLookAhead):
    """Receding-horizon DP over a preview of the front car's next speeds (``profile``, read
    ``horizon_steps`` ahead of the observation's time), or with ``predictor`` over its
    predictions instead (``[dp] front_predictor`` over ``horizon_steps``: a longer
    look-ahead without a link)."""

    name = "dp-preview"

    def __init__(
        self,
        table: ValueTable,
        models: Models,
        config: Config,
        profile: DriveCycle,
        horizon_steps: int,
        predictor: FrontSpeedPredictor | None = None,
    ) -> None:
        dp = config.dp
        super().__init__(
            table, models, config, dp.forward2_speed_step_mps, dp.forward2_refine_step_mps
        )
        if horizon_steps < 1:
            raise ValueError(f"a preview needs at least one step, not {horizon_steps}")
        self.profile, self.horizon_steps = profile, horizon_steps
        if predictor is not None and predictor.horizon_steps != horizon_steps:
            raise ValueError("the predictor's horizon is not the preview's")
        self.predictor = predictor
        self.front_history_mps: list[float] = []
        c = config.constraints
        moves = grid_moves(models, table.speed, self.dt, c, dp.full_throttle_moves, dp.energy)
        self.grid_args = CarFollowingGrid(
            table.gap, table.speed, moves, config.constraints, self.dt
        ).kernel_arguments()

    def reset(self) -> None:
        self.front_history_mps = []

    def preview_mps(self, obs: Observation) -> np.ndarray:
        """The front car's speeds now and at the next ``horizon_steps`` steps (parked after
        the profile's end, or predicted), clipped to the table's front-speed axis."""
        if self.predictor is not None:
            vf = float(np.clip(obs.front_speed_mps, 0.0, self.speed_max))
            self.front_history_mps = remember(self.front_history_mps, vf, self.predictor)
            return np.asarray(self.predictor.predict(self.front_history_mps, self.speed_max))
        k = round((obs.time_s - float(self.profile.time_s[0])) / self.dt)
        ahead = [front_speeds(self.profile, k + h)[0] for h in range(self.horizon_steps + 1)]
        return np.clip(np.array(ahead), 0.0, self.speed_max)

    def first_step_value(self, front_mps: np.ndarray) -> np.ndarray:
        """V_1(d, v) on the table's (gap, speed) grid: the preview's backward induction from
        the table at its last front speed."""
        table = self.table
        k, w = table.front_speed.locate(front_mps[-1])
        value = (1.0 - w) * table.value_J[:, :, k] + w * table.value_J[:, :, k + 1]
        out_value = np.empty_like(value)
        out_policy = np.empty(value.shape, dtype=np.int64)
        for h in range(self.horizon_steps - 1, 0, -1):
            front = (front_mps[h], front_mps[h + 1])
            value = backward_step(self.grid_args, value, front, self.dt, out_value, out_policy)
        return value

    def costs(
        self, d: float, v: float, front_mps: np.ndarray, value: np.ndarray, cand: np.ndarray
    ) -> np.ndarray:
        """Q of each candidate next speed against V_1 (inf where the move is infeasible)."""
        move = self.step_cost(v, cand)
        gap_m = d + 0.5 * (front_mps[0] + front_mps[1]) * self.dt - move.host_dx_m
        (i, wg), (j, wv) = self.table.gap.locate(gap_m), self.table.speed.locate(cand)
        looked = (1.0 - wg) * ((1.0 - wv) * value[i, j] + wv * value[i, j + 1]) + wg * (
            (1.0 - wv) * value[i + 1, j] + wv * value[i + 1, j + 1]
        )
        looked = capped_value_J(looked, self.config.constraints, gap_m, cand)
        q = move.cost_J + np.minimum(looked, INFEASIBLE_COST_J)
        return np.where(move.feasible, q, np.inf)

    def act(self, obs: Observation) -> Action:
        d, v, vf = self.measured(obs, self.speed_max)
        front = self.preview_mps(obs)
        front[0] = vf
        value = self.first_step_value(front)
        cand = self.candidates(v)
        q = self.costs(d, v, front, value, cand)
        self.last_step_infeasible = not np.min(q) < INFEASIBLE_THRESHOLD_J
        if self.last_step_infeasible:
            chosen = self.fallback(d, v, vf)
        else:
            fine = self.refined(float(cand[int(np.argmin(q))]))
            chosen = float(fine[np.argmin(self.costs(d, v, front, value, fine))])
        return command_for_speed(self.models, v, chosen, self.dt)
