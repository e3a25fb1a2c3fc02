"""Evaluate named policies on drive cycles: one row of figures per (policy, cycle, protocol).

Every cycle's front-vehicle run is computed once and is the reference for
``ratio_vs_front_pct``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

from .config import Config
from .cycles import DriveCycle, load_cycle
from .errors import EcoAccError
from .model import Models, build_models
from .simulation.metrics import ratio_vs_front_pct
from .simulation.registry import FRONT, PolicyContext, make_policy, policy_names
from .simulation.simulator import EvalProtocol, SimResult, simulate, simulate_front

#: The keys every result row starts with (the JSON contract of ``ecoacc evaluate``).
HEADLINE_KEYS = (
    "policy",
    "cycle",
    "protocol",
    "distance_m",
    "energy_kWh",
    "model_energy_kWh",
    "km_per_kWh",
    "ratio_vs_front_pct",
    "min_gap_m",
    "max_gap_m",
    "collisions",
    "gap_violations",
)


@dataclass
class Evaluation:
    """The runs of one evaluation and their result rows (same order)."""

    runs: list[SimResult]
    rows: list[dict[str, Any]]


def evaluate(
    policies: Sequence[str],
    cycles: Sequence[str | DriveCycle],
    protocols: Iterable[str],
    config: Config,
    models: Models | None = None,
    progress: bool = True,
) -> Evaluation:
    """Run every policy on every cycle under every protocol."""
    _check_policy_names(policies)
    models = models or build_models(config)
    loaded = [c if isinstance(c, DriveCycle) else load_cycle(c) for c in cycles]
    jobs = [(c, EvalProtocol(p), name) for c in loaded for p in protocols for name in policies]
    runs, rows = [], []
    fronts: dict[tuple[str, str], SimResult] = {}
    for cycle, protocol, name in tqdm(
        jobs, desc="evaluate", unit="run", disable=not progress, leave=False
    ):
        key = (cycle.source, protocol.value)
        if key not in fronts:
            fronts[key] = simulate_front(cycle, models, config, protocol)
        run = (
            fronts[key] if name == FRONT else _simulate_named(name, cycle, protocol, models, config)
        )
        runs.append(run)
        rows.append(result_row(run, fronts[key]))
    return Evaluation(runs, rows)


def _check_policy_names(policies: Sequence[str]) -> None:
    known = policy_names()
    for name in policies:
        if name not in known:
            raise EcoAccError(f"unknown policy '{name}' (known: {', '.join(known)})")


def _simulate_named(
    name: str, cycle: DriveCycle, protocol: EvalProtocol, models: Models, config: Config
) -> SimResult:
    policy = make_policy(name, PolicyContext(models, config, cycle))
    return simulate(policy, cycle, models, config, protocol)


def result_row(run: SimResult, front: SimResult) -> dict[str, Any]:
    """The JSON row of a run: headline keys first, then every other metric."""
    metrics = dict(run.metrics)
    metrics["ratio_vs_front_pct"] = ratio_vs_front_pct(run.metrics, front.metrics)
    row: dict[str, Any] = {"policy": run.policy, "cycle": run.cycle, "protocol": run.protocol}
    row.update({key: metrics.pop(key, None) for key in HEADLINE_KEYS[3:]})
    row.update(metrics)
    return row
