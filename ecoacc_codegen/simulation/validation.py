"""Ranking candidates in closed loop on the validation cycles, never on an evaluation cycle.

Every choice made from closed-loop results (ADP's seed, RL's DAgger round and checkpoint,
a teacher's chain) reads :func:`validation_score` or, for an agent driving its own
environment, the same cycles (:func:`ranking_cycles`: ``[validation] cycles`` and the
candidate's own training cycles driven backwards, trip protocol). The evaluation cycles are
for reporting only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import DriveCycle, load_cycle, reversed_names
from ..model import Models
from .policy import Policy
from .simulator import EvalProtocol, simulate, simulate_front


def front_km_per_kwh(models: Models, config: Config, cycles: Sequence[str]) -> dict[str, float]:
    """The front car's own km/kWh on each of ``cycles`` (paper protocol): the ratios' base."""
    return {name: _front_km_per_kwh(load_cycle(name), models, config) for name in cycles}


def _front_km_per_kwh(cycle: DriveCycle, models: Models, config: Config) -> float:
    return float(simulate_front(cycle, models, config).metrics["km_per_kWh"])


def ranking_cycles(config: Config, training_cycles: Sequence[str]) -> tuple[str, ...]:
    """The cycles that rank a candidate trained on ``training_cycles``."""
    own = reversed_names(training_cycles) if config.validation.reversed_training_cycles else ()
    return tuple(config.validation.cycles) + own


def validation_score(
    make_policy: Callable[[], Policy],
    models: Models,
    config: Config,
    training_cycles: Sequence[str],
) -> dict[str, Any]:
    """Each ranking cycle driven once (trip protocol) by a fresh policy: the mean ratio of
    km/kWh to the front car as ``score``; with collisions, gaps outside the window (beyond the
    largest, inside the smallest ``d0 + t_h v``) or unfinished trips it is minus the count of
    such steps and trips instead (below any clean run)."""
    cycles: dict[str, dict[str, Any]] = {}
    for name in ranking_cycles(config, training_cycles):
        cycle = load_cycle(name)
        front = _front_km_per_kwh(cycle, models, config)
        metrics = simulate(make_policy(), cycle, models, config, EvalProtocol.TRIP).metrics
        cycles[name] = {
            "ratio_to_front": float(metrics["km_per_kWh"] / front),
            "collisions": int(metrics["collisions"]),
            "gap_violations": int(metrics["gap_violations"]),
            "margin_violations": int(metrics["margin_violations"]),
            "trip_completed": bool(metrics["trip_completed"]),
        }
    faults = sum(
        c["collisions"]
        + c["gap_violations"]
        + c["margin_violations"]
        + (0 if c["trip_completed"] else 1)
        for c in cycles.values()
    )
    ratios = [c["ratio_to_front"] for c in cycles.values()]
    return {"score": -float(faults) if faults else float(np.mean(ratios)), "cycles": cycles}
