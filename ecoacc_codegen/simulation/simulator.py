"""Closed-loop software-in-the-loop simulation of the host following the front vehicle.

The front vehicle drives the cycle's trace; the host starts ``d(0)`` behind
it at ``v(0)`` and is driven by a policy through :func:`.vehicle_step.step_vehicle`.

Protocols (docs/design.md, "Protocols"):

- ``paper``: the run ends with the cycle, wherever the host is (the paper's).
- ``trip``: after the cycle the front vehicle stays parked and the run goes on
  until the host has stopped within ``trip_stop_gap_m`` behind it (or the
  ``trip_timeout_s`` runs out: ``trip_completed`` is then false), so both cars
  cover the same road and end at rest. A trace that ends in motion is first
  extended by braking to rest at ``trip_end_decel_mps2`` (:mod:`.trip`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..model import Models
from .metrics import run_metrics, trace_following_metrics
from .policy import (
    Action,
    FrontTrackingPolicy,
    Observation,
    Policy,
    to_motor_brake,
)
from .trip import trip_done, trip_front_profile, warn_trip_end
from .vehicle_step import StepResult, step_vehicle_substeps

_log = logging.getLogger(__name__)


class EvalProtocol(StrEnum):
    """How a run ends (see the module docstring)."""

    PAPER = "paper"
    TRIP = "trip"


@dataclass
class SimResult:
    """One closed-loop run: its trajectory (arrays over time) and its metrics."""

    policy: str
    cycle: str
    protocol: str
    trajectory: dict[str, np.ndarray]
    metrics: dict[str, Any] = field(default_factory=dict)


_STATE_KEYS = ("time_s", "gap_m", "speed_mps", "front_speed_mps", "distance_m", "front_distance_m")
_STEP_KEYS = (
    "motor_force_N",
    "brake_force_N",
    "plant_energy_J",
    "model_energy_J",
    "road_load_N",
    "step_distance_m",
    "limited",
    "flagged",
)


def simulate(
    policy: Policy,
    cycle: DriveCycle,
    models: Models,
    config: Config,
    protocol: EvalProtocol | str = EvalProtocol.PAPER,
) -> SimResult:
    """Run ``policy`` as the host behind the front vehicle on ``cycle``."""
    return _run(policy, cycle, models, config, EvalProtocol(protocol), follow=True)


def simulate_front(
    cycle: DriveCycle,
    models: Models,
    config: Config,
    protocol: EvalProtocol | str = EvalProtocol.PAPER,
) -> SimResult:
    """The front vehicle's own run (the reference row): the same car on the trace, no gap.

    Its metrics also say how closely the car drove the trace
    (:func:`.metrics.trace_following_metrics`): a trace beyond the car's torque or
    speed limits is driven as closely as the limits allow, and a trace beyond the
    top speed is logged as a warning.
    """
    protocol = EvalProtocol(protocol)
    dt = config.simulation.time_step_s
    trace = cycle.resample(dt)
    warn_beyond_top_speed(trace, models, config)
    if protocol is EvalProtocol.TRIP:
        warn_trip_end(trace, config.simulation.trip_end_decel_mps2)
    profile = front_profile(cycle, config, protocol)
    tracker = FrontTrackingPolicy(profile, models, dt)
    run = _run(tracker, cycle, models, config, protocol, follow=False)
    run.metrics.update(trace_following_metrics(run.trajectory, profile.speed_mps))
    return run


def front_profile(cycle: DriveCycle, config: Config, protocol: EvalProtocol | str) -> DriveCycle:
    """The front car's speeds at every step under ``protocol`` (parked after the end)."""
    sim = config.simulation
    if EvalProtocol(protocol) is EvalProtocol.TRIP:
        return trip_front_profile(cycle, sim.time_step_s, sim.trip_end_decel_mps2)
    return cycle.resample(sim.time_step_s)


def vehicle_top_speed_mps(models: Models, config: Config) -> float:
    """The highest speed the car may drive: the speed limit, the motor map's end, or
    where the motor's torque limit reaches 0."""
    top = min(config.constraints.speed_max_mps, models.plant.speed_max_mps)
    motor_top = models.plant.limit_top_speed_mps
    return top if motor_top is None else min(top, motor_top)


def warn_beyond_top_speed(trace: DriveCycle, models: Models, config: Config) -> None:
    """Log a warning when a trace asks for more than the car's top speed."""
    top = vehicle_top_speed_mps(models, config)
    peak = float(np.max(trace.speed_mps))
    if peak > top:
        steps = int(np.sum(trace.speed_mps > top))
        _log.warning(
            "cycle '%s' asks for up to %.1f m/s, beyond the vehicle's top speed of %.1f m/s "
            "(%d samples): the front vehicle drives it at the top speed",
            trace.name,
            peak,
            top,
            steps,
        )


def _run(
    policy: Policy,
    cycle: DriveCycle,
    models: Models,
    config: Config,
    protocol: EvalProtocol,
    follow: bool,
) -> SimResult:
    sim = config.simulation
    dt = sim.time_step_s
    trace = front_profile(cycle, config, protocol)
    n_cycle = cycle.resample(dt).time_s.size - 1  # the trip's time-out counts from here
    n_front = trace.time_s.size - 1  # the front car parked from here on
    extra = math.ceil(sim.trip_timeout_s / dt) if protocol is EvalProtocol.TRIP and follow else 0
    log: dict[str, list[Any]] = {key: [] for key in _STATE_KEYS + _STEP_KEYS}
    t, v = float(trace.time_s[0]), sim.initial_speed_mps
    x, x_front = 0.0, 0.0
    gap0 = sim.initial_gap_m if follow else math.nan
    completed = False
    policy.reset()
    for k in range(max(n_cycle + extra, n_front)):
        vf, vf_next = front_speeds(trace, k)
        gap = gap0 + x_front - x
        _log_state(log, t, gap, v, vf, x, x_front)
        action = policy.act(Observation(t, gap, v, vf))
        step = plant_step(models, config, action, v)
        _log_step(log, step)
        log["flagged"].append(bool(getattr(policy, "last_step_infeasible", False)))
        v, x = step.speed_next_mps, x + step.distance_m
        x_front += 0.5 * (vf + vf_next) * dt
        t += dt
        if k + 1 >= n_front and (protocol is EvalProtocol.PAPER or not follow):
            break
        if k + 1 >= n_front and trip_done(v, gap0 + x_front - x, sim.trip_stop_gap_m):
            completed = True
            break
    _log_state(log, t, gap0 + x_front - x, v, front_speeds(trace, k + 1)[0], x, x_front)
    trajectory = {key: np.asarray(values) for key, values in log.items()}
    metrics = run_metrics(trajectory, config, follow)
    if protocol is EvalProtocol.TRIP:
        metrics["trip_completed"] = completed if follow else True
    return SimResult(policy.name, cycle.name, protocol.value, trajectory, metrics)


def front_speeds(trace: DriveCycle, k: int) -> tuple[float, float]:
    """Front speed at sample k and k+1 of a front profile; parked (0) after its end."""
    n = trace.speed_mps.size
    now = float(trace.speed_mps[k]) if k < n else 0.0
    nxt = float(trace.speed_mps[k + 1]) if k + 1 < n else 0.0
    return now, nxt


def plant_step(models: Models, config: Config, action: Action, speed_mps: float) -> StepResult:
    """The host's plant over one control step under ``action`` (at [simulation]
    plant_substeps): the step every closed loop drives."""
    sim = config.simulation
    motor, brake = to_motor_brake(models, action, speed_mps, sim.time_step_s)
    return step_vehicle_substeps(
        models,
        speed_mps,
        motor,
        brake,
        sim.time_step_s,
        config.constraints.speed_max_mps,
        sim.plant_substeps,
    )


def _log_state(
    log: dict[str, list[Any]], t: float, gap: float, v: float, vf: float, x: float, x_front: float
) -> None:
    for key, value in zip(_STATE_KEYS, (t, gap, v, vf, x, x_front), strict=True):
        log[key].append(value)


def _log_step(log: dict[str, list[Any]], step: StepResult) -> None:
    log["motor_force_N"].append(step.motor_force_N)
    log["brake_force_N"].append(step.brake_force_N)
    log["plant_energy_J"].append(step.plant_energy_J)
    log["model_energy_J"].append(step.model_energy_J)
    log["road_load_N"].append(step.road_load_N)
    log["step_distance_m"].append(step.distance_m)
    log["limited"].append(step.limited)
