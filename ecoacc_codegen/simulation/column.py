"""A column of hosts behind one front vehicle: each host follows the car ahead of it.

Car 0 is the front vehicle and drives the trace exactly, as in
:func:`.simulator.simulate`; host ``i`` (1..N) measures its gap to car ``i - 1``
and that car's speed as its front speed. Every host has its own policy instance and
is stepped by the simulator's :func:`.simulator.plant_step`; all hosts observe the
state at the start of a step, then all move (a synchronous update), so the first host
of a column drives exactly the run :func:`.simulator.simulate` gives it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..errors import EcoAccError
from ..model import Models
from .policy import Observation, Policy
from .simulator import front_speeds, plant_step


@dataclass
class ColumnRun:
    """One column's trajectories: row 0 of the car arrays is the front vehicle, row ``i``
    host ``i``; the host arrays (gaps, forces, energies) have one row per host."""

    policies: list[str]  # each host's policy name, host 1 first
    time_s: np.ndarray  # (T + 1,)
    speed_mps: np.ndarray  # (N + 1, T + 1)
    position_m: np.ndarray  # (N + 1, T + 1), the front vehicle starts at 0 m
    gap_m: np.ndarray  # (N, T + 1): host i's gap to car i - 1 in row i - 1
    motor_force_N: np.ndarray  # (N, T)
    brake_force_N: np.ndarray  # (N, T)
    plant_energy_J: np.ndarray  # (N,)
    limited_steps: np.ndarray  # (N,) steps whose command the plant limited

    @property
    def cars(self) -> int:
        """Hosts in the column (the front vehicle not counted)."""
        return len(self.policies)

    def collision_samples(self) -> np.ndarray:
        """Per host, the samples at which it is at or past the car ahead (gap <= 0)."""
        return np.sum(self.gap_m <= 0.0, axis=1)


def simulate_column(
    policies: Sequence[Policy],
    front: DriveCycle,
    models: Models,
    config: Config,
    initial_gaps_m: float | Sequence[float],
    initial_speed_mps: float | None = None,
) -> ColumnRun:
    """Drive ``front``'s trace with the hosts ``policies`` behind it, host 1 first.

    ``initial_gaps_m``: each host's gap to the car ahead at the start (one value for
    all); ``initial_speed_mps``: every host's starting speed (default: the trace's first).
    """
    n = len(policies)
    if n < 1:
        raise EcoAccError("a column needs at least one host")
    gaps0 = np.broadcast_to(np.asarray(initial_gaps_m, dtype=float), (n,)).copy()
    if np.any(~np.isfinite(gaps0)) or np.any(gaps0 <= 0.0):
        raise EcoAccError(f"initial gaps must be positive metres, got {gaps0.tolist()}")
    sim = config.simulation
    dt = sim.time_step_s
    trace = front.resample(dt)
    steps = trace.time_s.size - 1
    v0 = float(trace.speed_mps[0]) if initial_speed_mps is None else float(initial_speed_mps)
    speed = np.empty((n + 1, steps + 1))
    distance = np.zeros((n + 1, steps + 1))  # driven since the start
    motor = np.empty((n, steps))
    brake = np.empty((n, steps))
    energy = np.zeros(n)
    limited = np.zeros(n, dtype=int)
    speed[0, 0], speed[1:, 0] = trace.speed_mps[0], v0
    for policy in policies:
        policy.reset()
    for k in range(steps):
        t = float(trace.time_s[k])
        actions = [
            policy.act(
                Observation(
                    t,
                    float(gaps0[i - 1] + distance[i - 1, k] - distance[i, k]),
                    float(speed[i, k]),
                    float(speed[i - 1, k]),
                )
            )
            for i, policy in enumerate(policies, start=1)
        ]
        vf, vf_next = front_speeds(trace, k)
        speed[0, k + 1] = vf_next
        distance[0, k + 1] = distance[0, k] + 0.5 * (vf + vf_next) * dt
        for i, action in enumerate(actions, start=1):
            step = plant_step(models, config, action, float(speed[i, k]))
            speed[i, k + 1] = step.speed_next_mps
            distance[i, k + 1] = distance[i, k] + step.distance_m
            motor[i - 1, k], brake[i - 1, k] = step.motor_force_N, step.brake_force_N
            energy[i - 1] += step.plant_energy_J
            limited[i - 1] += int(step.limited)
    return ColumnRun(
        policies=[p.name for p in policies],
        time_s=np.asarray(trace.time_s, dtype=float),
        speed_mps=speed,
        position_m=distance - np.concatenate(([0.0], np.cumsum(gaps0)))[:, None],
        gap_m=gaps0[:, None] + distance[:-1] - distance[1:],
        motor_force_N=motor,
        brake_force_N=brake,
        plant_energy_J=energy,
        limited_steps=limited,
    )
