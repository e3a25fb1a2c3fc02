"""ADP-Forward's search with different cost-to-go functions: the network, and the DP tables.

Separates what the network's fit costs from what its table costs: the same look-ahead
(:class:`~ecoacc_codegen.adp.controller.AdpForwardPolicy`) with its value function
replaced by trilinear interpolation of the network's own (finer) table and of the DP
controllers' table, beside DP-II, on the cycles under one protocol.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..adp.artifact import adp_value_table, ensure_adp_model
from ..adp.controller import AdpForwardPolicy
from ..config import Config
from ..cycles import load_cycle
from ..dp.grid import interp_trilinear
from ..dp.moves import INFEASIBLE_COST_J
from ..dp.table import ValueTable, ensure_value_table, training_cycles
from ..model import build_models
from ..policies import PolicyContext, make_policy
from ..simulation.simulator import simulate, simulate_front

_log = logging.getLogger(__name__)


class TableValueFunction:
    """A DP table in the place of the value network: (value J, feasibility logit +-1), a
    state feasible where its value is below the cap the network's feasibility head is
    trained on (``[adp] feasible_value_cap`` of the infeasible cost)."""

    def __init__(self, table: ValueTable, metadata: dict[str, str], cap_J: float) -> None:
        self.table, self.metadata, self.cap_J = table, metadata, cap_J

    def __call__(
        self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        gap_m, speed_mps, front_mps = np.broadcast_arrays(gap_m, speed_mps, front_mps)
        value = interp_trilinear(self.table.value_J, self.table.axes, gap_m, speed_mps, front_mps)
        return value, np.where(value < self.cap_J, 1.0, -1.0)


@dataclass(frozen=True)
class AdpValueRow:
    """One closed-loop run of the study."""

    value_function: str
    cycle: str
    ratio_vs_front_pct: float
    max_gap_m: float
    rms_jerk_mps3: float
    collisions: int


def run_adp_value_study(
    config: Config, cycles: Sequence[str], protocol: str, artifacts: Path
) -> list[AdpValueRow]:
    """ADP-Forward with the network, its table and the controllers' table; DP-II beside."""
    models = build_models(config)
    train = training_cycles(config)
    tables = artifacts / "dp"
    network = ensure_adp_model(config, models, train, artifacts, progress=True)
    cap_J = config.adp.feasible_value_cap * INFEASIBLE_COST_J
    sources: dict[str, Any] = {
        "network": network,
        "network's table": TableValueFunction(
            adp_value_table(config, models, train, tables), network.metadata, cap_J
        ),
        "controllers' table": TableValueFunction(
            ensure_value_table(config, models, train, tables), network.metadata, cap_J
        ),
    }
    rows = []
    for name in cycles:
        cycle = load_cycle(name)
        front = simulate_front(cycle, models, config, protocol).metrics["km_per_kWh"]
        policies = {label: AdpForwardPolicy(fn, models, config) for label, fn in sources.items()}
        context = PolicyContext(models, config, cycle, protocol, artifacts, progress=False)
        policies["DP-II (controllers' table)"] = make_policy("dp2", context)
        for label, policy in policies.items():
            run = simulate(policy, cycle, models, config, protocol)
            rows.append(_row(label, name, run.metrics, front))
            _log.info("%s on %s: %.1f %%", label, name, rows[-1].ratio_vs_front_pct)
    return rows


def _row(label: str, cycle: str, metrics: dict[str, Any], front_km_per_kWh: float) -> AdpValueRow:
    return AdpValueRow(
        value_function=label,
        cycle=cycle,
        ratio_vs_front_pct=100.0 * metrics["km_per_kWh"] / front_km_per_kWh,
        max_gap_m=float(metrics["max_gap_m"]),
        rms_jerk_mps3=float(metrics["rms_jerk_mps3"]),
        collisions=int(metrics["collisions"]),
    )


def markdown_table(
    rows: Sequence[AdpValueRow], protocol: str, config_file: str | None = None
) -> str:
    cycles = list(dict.fromkeys(r.cycle for r in rows))
    labels = list(dict.fromkeys(r.value_function for r in rows))
    by = {(r.value_function, r.cycle): r for r in rows}
    head = ["cost-to-go", *cycles, *(f"RMS jerk {c} [m/s³]" for c in cycles)]
    lines = [
        f"# ADP-Forward's cost-to-go, {protocol} protocol: ratio to the front vehicle [%]",
        "",
        f"`ecoacc study adp-values --protocol {protocol}"
        + (f" --config {config_file}`" if config_file else "` (the defaults)"),
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join(["---"] + ["---:"] * (len(head) - 1)) + " |",
    ]
    for label in labels:
        ratios = [f"{by[label, c].ratio_vs_front_pct:.1f}" for c in cycles]
        jerks = [f"{by[label, c].rms_jerk_mps3:.2f}" for c in cycles]
        lines.append("| " + " | ".join([label, *ratios, *jerks]) + " |")
    return "\n".join(lines)
