"""Greedy evaluation of an agent during training: whole cycles from their start.

The score ranks checkpoints: a run that ends early (collision, gap lost) scores
below every complete one, by how far it got; complete runs score by their mean
km/kWh relative to the front vehicle's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import load_cycle
from ..model import Models
from ..simulation.simulator import simulate_front
from .env import EcoAccEnv

J_PER_KWH = 3.6e6


@dataclass(frozen=True)
class CycleEvaluation:
    cycle: str
    completed_share: float  # steps driven / cycle steps
    ended_by: str
    km_per_kWh: float | None
    ratio_to_front: float | None


def front_km_per_kwh(models: Models, config: Config, cycles: tuple[str, ...]) -> dict[str, float]:
    return {
        name: float(simulate_front(load_cycle(name), models, config).metrics["km_per_kWh"])
        for name in cycles
    }


def evaluate_greedy(agent: Any, env: EcoAccEnv, front: dict[str, float]) -> list[CycleEvaluation]:
    """Each training cycle once from its start, deterministic actions (paper protocol)."""
    out = []
    for cycle in env.cycles:
        options = {"cycle": cycle.name, "exploring_start": False, "trip": False}
        obs, _ = env.reset(options=options)
        energy = distance = 0.0
        steps, n = 0, cycle.speed_mps.size - 1
        ended = "cycle end"
        while True:
            action, _ = agent.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            energy += info["plant_energy_J"]
            distance += info["distance_m"]
            steps += 1
            if terminated:
                ended = "collision" if info["collision"] else "gap lost"
            if terminated or truncated:
                break
        kpk = distance / 1000.0 / (energy / J_PER_KWH) if energy > 0 else None
        ratio = kpk / front[cycle.name] if kpk is not None and ended == "cycle end" else None
        out.append(CycleEvaluation(cycle.name, steps / n, ended, kpk, ratio))
    return out


def score(results: list[CycleEvaluation]) -> float:
    """Higher is better: incomplete runs below 0 (by the share driven), complete ones > 0."""
    if any(r.ended_by != "cycle end" for r in results):
        return float(np.mean([r.completed_share for r in results])) - 1.0
    return float(np.mean([r.ratio_to_front for r in results]))
