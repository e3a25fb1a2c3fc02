"""Greedy evaluation of an agent during training: whole cycles from their start, to the trip's end.

Each ranking cycle (``[validation] cycles`` and the training cycles driven backwards) and each
training cycle is driven once, as the trip protocol does (after the cycle the front car stays
parked until the host has stopped behind it); the paper protocol's figures are read at the
cycle's end of the same run. The score ranks DAgger rounds and checkpoints: a run that ends
early (collision, gap lost, the trip not completed) scores below every complete one, by how
far it got; complete runs score by the mean of both protocols' km/kWh relative to the front
vehicle's. A candidate that does not complete its training trips ranks below every one that
does (:func:`candidate_figures`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..simulation.validation import front_km_per_kwh
from .env import EcoAccEnv

__all__ = [
    "ENDED_BY_WORDS",
    "CycleEvaluation",
    "candidate_figures",
    "evaluate_greedy",
    "front_km_per_kwh",
    "score",
    "training_objective",
]

J_PER_KWH = 3.6e6
#: How a greedy run that did not finish ended (``CycleEvaluation.ended_by``), in words: the
#: environment's "collision" is the gap at or inside the safety margin ``d0 + t_h v``.
ENDED_BY_WORDS = {
    "collision": "inside the smallest gap",
    "gap lost": "beyond the largest gap",
    "trip timed out": "trip not finished",
}


@dataclass(frozen=True)
class CycleEvaluation:
    cycle: str
    completed_share: float  # steps driven / cycle steps
    ended_by: str  # trip done, collision, gap lost or trip timed out
    km_per_kWh: float | None  # paper protocol: at the cycle's end
    ratio_to_front: float | None
    trip_ratio_to_front: float | None
    return_: float = float("nan")  # the run's undiscounted sum of the training reward


def _km_per_kwh(distance_m: float, energy_J: float) -> float | None:
    return distance_m / 1000.0 / (energy_J / J_PER_KWH) if energy_J > 0 else None


def evaluate_greedy(agent: Any, env: EcoAccEnv, front: dict[str, float]) -> list[CycleEvaluation]:
    """Each of the environment's cycles once from its start to the trip's end, deterministic
    actions."""
    out = []
    for cycle in env.cycles:
        options = {"cycle": cycle.name, "exploring_start": False, "trip": True}
        obs, _ = env.reset(options=options)
        energy = distance = reward_sum = 0.0
        steps, n = 0, cycle.speed_mps.size - 1
        paper: float | None = None
        ended = "trip done"
        while True:
            action, _ = agent.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            reward_sum += float(reward)
            energy += info["plant_energy_J"]
            distance += info["distance_m"]
            steps += 1
            if steps == n and not terminated:
                paper = _km_per_kwh(distance, energy)
            if terminated:
                ended = "collision" if info["collision"] else "gap lost"
            elif truncated and not info["trip_done"]:
                ended = "trip timed out"
            if terminated or truncated:
                break
        done = ended == "trip done"
        trip = _km_per_kwh(distance, energy)
        out.append(
            CycleEvaluation(
                cycle.name,
                min(steps / n, 1.0),
                ended,
                paper,
                paper / front[cycle.name] if paper is not None and done else None,
                trip / front[cycle.name] if trip is not None and done else None,
                reward_sum,
            )
        )
    return out


def score(results: list[CycleEvaluation]) -> float:
    """Higher is better: incomplete runs below 0 (by the share driven), complete ones > 0."""
    if any(r.ended_by != "trip done" for r in results):
        return float(np.mean([r.completed_share for r in results])) - 1.0
    return float(np.mean([0.5 * (r.ratio_to_front + r.trip_ratio_to_front) for r in results]))


def candidate_figures(
    ranking: list[CycleEvaluation], training: list[CycleEvaluation]
) -> dict[str, Any]:
    """A candidate policy's figures from its greedy runs on the ranking cycles and on its
    training cycles: ``score`` ranks it (:func:`score` of the ranking runs; a candidate that
    does not complete every training trip scores :func:`score` of those instead, below every
    complete one); ``objective`` is the energy objective on the training trips
    (:func:`score` of them) and ``return`` their mean undiscounted return."""
    complete = all(r.ended_by == "trip done" for r in training)
    return {
        "score": score(ranking) if complete else score(training),
        "objective": score(training),
        "return": float(np.mean([r.return_ for r in training])),
        "cycles": [r.__dict__ for r in ranking],
        "training_cycles": [r.__dict__ for r in training],
    }


def training_objective(figures: dict[str, Any]) -> float | None:
    """The energy objective of a candidate's recorded training trips (None: not recorded)."""
    runs = figures.get("training_cycles")
    if not runs:
        return None
    return score([CycleEvaluation(**run) for run in runs])
