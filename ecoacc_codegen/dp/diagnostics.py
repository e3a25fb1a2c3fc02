"""How much of a DP table is the infeasible cost: the discounted probability, under the
table's own greedy policy, of ever leaving the feasible set.

A table whose values are mostly ``INFEASIBLE_COST_J`` times a small probability steers its
controllers away from wherever that probability grows (a large gap, a fast front car), not
by energy. The probability is the policy's value with zero stage costs and 1 for leaving
(policy evaluation by sweeps: after ``sweeps`` sweeps, a lower bound within
``discount ** sweeps`` of it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..model import Models
from . import kernels
from .engine import CarFollowingGrid, chain_arguments
from .moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J, grid_moves
from .table import ValueTable

#: Evaluation sweeps of the leaving probability (0.999 ** 5000 = 0.7 %).
RISK_SWEEPS = 5000


@dataclass(frozen=True)
class InfeasibleRisk:
    """The leaving probability over the feasible states, and its share of the values."""

    probability: np.ndarray  # (nd, nv, nvf), NaN where infeasible
    share_of_value: np.ndarray  # INFEASIBLE_COST_J * probability / V, NaN where infeasible
    sweeps: int

    def summary(self) -> dict[str, float]:
        p, s = self.probability, self.share_of_value
        return {
            "feasible_states": int(np.sum(np.isfinite(p))),
            "probability_median": float(np.nanmedian(p)),
            "probability_p90": float(np.nanpercentile(p, 90)),
            "probability_max": float(np.nanmax(p)),
            "share_of_value_median": float(np.nanmedian(s)),
            "sweeps": self.sweeps,
        }


def infeasible_risk(
    table: ValueTable, models: Models, config: Config, sweeps: int = RISK_SWEEPS
) -> InfeasibleRisk:
    """The discounted probability of leaving the feasible set from every state."""
    dt = config.simulation.time_step_s
    moves = grid_moves(models, table.speed, dt, config.constraints, config.dp.full_throttle_moves)
    grid = CarFollowingGrid(table.gap, table.speed, moves, config.constraints, dt)
    args = {**grid.kernel_arguments(), **chain_arguments(table.chain, dt)}
    args["discount"] = table.discount
    shape = table.value_J.shape
    policy = np.zeros(shape, dtype=np.int64)
    scratch = np.empty(shape)
    kernels.stationary_sweep(
        table.value_J, policy, True, **args, out_value=scratch, out_policy=policy
    )
    args["cost"] = np.zeros_like(args["cost"])
    risk, out = np.zeros(shape), np.empty(shape)
    ignored = np.empty(shape, dtype=np.int64)
    for _ in range(sweeps):
        kernels.stationary_sweep(risk, policy, False, **args, out_value=out, out_policy=ignored)
        risk, out = out, risk
    feasible = table.value_J < INFEASIBLE_THRESHOLD_J
    probability = np.where(feasible, risk / INFEASIBLE_COST_J, np.nan)
    share = np.where(feasible, risk / np.maximum(table.value_J, 1.0), np.nan)
    return InfeasibleRisk(probability, share, sweeps)
