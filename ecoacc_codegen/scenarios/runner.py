"""The scenario runner: the plant driven truthfully, the controller fed what a sensor measures.

Each control step the runner has the scenario's :class:`.timeline.Timeline` apply the
events due, take the true gap to the actual front car (collisions are judged on it) and
make the measurement (bias, seeded Gaussian noise, the measurement delay, the target's
validity), asks the controller, and applies the command after the actuator delay. A
controller that takes a validity flag (:class:`ValidityAwarePolicy`, the exported C step)
is told when the target is not valid; any other controller is not asked then: the runner
holds the host's speed (zero acceleration, inside every comfort limit), the "target lost"
behaviour of docs/scenarios.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..config import Config, ConstraintsConfig
from ..model import Models
from ..simulation.comfort import safety_standstill_gap_m
from ..simulation.metrics import (
    CLOSING_MIN_SPEED_MPS,
    J_PER_KWH,
    TIME_GAP_MIN_SPEED_MPS,
    comfort_metrics,
    km_per_kwh,
)
from ..simulation.policy import Action, Observation, Policy, command_for_speed
from ..simulation.simulator import plant_step
from .spec import Scenario
from .timeline import Timeline


class ValidityAwarePolicy(Protocol):
    """A controller that can be told the target is not valid (the exported C step)."""

    name: str

    def reset(self) -> None: ...

    def act_measured(self, obs: Observation, valid: bool) -> Action: ...


@dataclass
class ScenarioRun:
    """One controller through one scenario: the trajectory (true values) and the figures."""

    scenario: str
    policy: str
    runner: str  # "python" or "c"
    trajectory: dict[str, np.ndarray] = field(repr=False)
    metrics: dict[str, Any]


_LOG_KEYS = (
    "time_s",
    "gap_m",  # true gap to the actual front car (nan: none)
    "speed_mps",
    "front_speed_mps",  # true (nan: none)
    "measured_gap_m",
    "measured_front_speed_mps",
    "target_valid",  # what the controller was told
    "flagged",
    "limited",
    "plant_energy_J",
    "model_energy_J",
    "distance_m",
)


def kept_standstill_gap_m(constraints: ConstraintsConfig, dt_s: float) -> float:
    """The gap the controllers keep to a standing car, as they measure it: the safety
    check's standstill gap, or ``d0`` without the check."""
    if constraints.safety_front_decel_mps2 <= 0.0:
        return constraints.standstill_gap_m
    return safety_standstill_gap_m(constraints, dt_s)


def constraints_knowing_delays(
    constraints: ConstraintsConfig, scenario: Scenario
) -> ConstraintsConfig:
    """``constraints`` with the safety check told the scenario's delays (they are the car's:
    its sensor's latency and its actuators' lag), where the profile has a check and the
    scenario's delays exceed the check's own."""
    c = constraints
    if c.safety_front_decel_mps2 <= 0.0:
        return c
    return dataclasses.replace(
        c,
        safety_measurement_delay_s=max(c.safety_measurement_delay_s, scenario.measurement_delay_s),
        safety_actuator_delay_s=max(c.safety_actuator_delay_s, scenario.actuator_delay_s),
    )


def run_scenario(
    policy: Policy | ValidityAwarePolicy,
    scenario: Scenario,
    models: Models,
    config: Config,
    runner: str = "python",
) -> ScenarioRun:
    """Drive ``policy`` as the host through ``scenario`` (the run ends with the trace or at
    the first collision)."""
    sim = config.simulation
    dt = sim.time_step_s
    _, act_steps = scenario.delay_steps(dt)
    gap0 = sim.initial_gap_m if scenario.initial_gap_m is None else scenario.initial_gap_m
    timeline = Timeline(scenario, models, dt, gap0, kept_standstill_gap_m(config.constraints, dt))
    trace = timeline.trace
    actions: deque[tuple[Action | None, bool]] = deque(
        [(None, False)] * act_steps, maxlen=act_steps + 1
    )
    v = scenario.initial_speed_mps
    v = float(trace.speed_mps[0]) if v is None else v
    x = 0.0
    log: dict[str, list[Any]] = {key: [] for key in _LOG_KEYS}
    was_valid, collision_at = True, None
    policy.reset()
    n = timeline.steps
    for k in range(n):
        t = timeline.time_s(k)
        s = timeline.sense(k, x, v)
        gap, vf, valid = s.gap_m, s.front_speed_mps, s.valid
        _log(log, t, gap, v, vf, s.measured_gap_m, s.measured_front_speed_mps, valid, x)
        if timeline.front is not None and gap <= 0.0:
            collision_at = (t, _closing_before_mps(log, v - vf))
            break
        if k == n - 1:
            break
        if valid and not was_valid and hasattr(policy, "forget_speed"):
            policy.forget_speed()  # the command layer's jerk state skipped the lost steps
        was_valid = valid
        obs = Observation(t, s.measured_gap_m, v, s.measured_front_speed_mps)
        actions.append(_command(policy, obs, valid))
        applied, flagged = actions[0]
        if applied is None:  # target lost (or the actuator's first steps): hold the speed
            applied = command_for_speed(models, v, v, dt)
        step = plant_step(models, config, applied, v)
        for key, value in (
            ("flagged", flagged),
            ("limited", step.limited),
            ("plant_energy_J", step.plant_energy_J),
            ("model_energy_J", step.model_energy_J),
        ):
            log[key].append(value)
        v, x = step.speed_next_mps, x + step.distance_m
        timeline.advance(k)
    trajectory = {key: np.asarray(values) for key, values in log.items()}
    metrics = scenario_metrics(trajectory, config, collision_at)
    metrics["avoidable"] = timeline.avoidable()
    return ScenarioRun(scenario.name, policy.name, runner, trajectory, metrics)


def _command(policy: Any, obs: Observation, valid: bool) -> tuple[Action | None, bool]:
    """(the controller's command, whether it flagged the step); None: a controller without
    a validity flag is not asked while the target is not valid."""
    if hasattr(policy, "act_measured"):
        command: Action | None = policy.act_measured(obs, valid)
    else:
        command = policy.act(obs) if valid else None
    flagged = command is not None and bool(getattr(policy, "last_step_infeasible", False))
    return command, flagged


def _closing_before_mps(log: dict[str, list[Any]], closing_now_mps: float) -> float:
    """The closing speed at the last sample before the contact (the contact lies between)."""
    if len(log["gap_m"]) < 2 or not math.isfinite(log["gap_m"][-2]):
        return closing_now_mps
    return log["speed_mps"][-2] - log["front_speed_mps"][-2]


def _log(
    log: dict[str, list[Any]],
    t: float,
    gap: float,
    v: float,
    vf: float,
    m_gap: float,
    m_vf: float,
    valid: bool,
    x: float,
) -> None:
    for key, value in (
        ("time_s", t),
        ("gap_m", gap),
        ("speed_mps", v),
        ("front_speed_mps", vf),
        ("measured_gap_m", m_gap),
        ("measured_front_speed_mps", m_vf),
        ("target_valid", valid),
        ("distance_m", x),
    ):
        log[key].append(value)


def scenario_metrics(
    traj: dict[str, np.ndarray], config: Config, collision_at: tuple[float, float] | None
) -> dict[str, Any]:
    """Safety and comfort figures on the true values (the samples with a front car)."""
    dt = config.simulation.time_step_s
    gap, v, vf = traj["gap_m"], traj["speed_mps"], traj["front_speed_mps"]
    has = np.isfinite(gap)
    ahead = has & (gap > 0.0)  # TTC and time gap: before any contact
    moving = ahead & (v > TIME_GAP_MIN_SPEED_MPS)
    closing = ahead & (v - np.where(has, vf, 0.0) > CLOSING_MIN_SPEED_MPS)
    energy = float(np.sum(traj["plant_energy_J"])) / J_PER_KWH
    distance = float(traj["distance_m"][-1])
    comfort = comfort_metrics(traj, config.constraints, dt) if v.size > 1 else {}
    return {
        "duration_s": float(traj["time_s"][-1] - traj["time_s"][0]),
        "collision": collision_at is not None,
        "collision_time_s": collision_at[0] if collision_at else None,
        "impact_speed_mps": collision_at[1] if collision_at else None,
        "min_gap_m": float(np.min(gap[has])) if has.any() else None,
        "min_time_gap_s": float(np.min(gap[moving] / v[moving])) if moving.any() else None,
        "min_ttc_s": float(np.min(gap[closing] / (v - vf)[closing])) if closing.any() else None,
        "time_without_target_s": float(np.sum(~traj["target_valid"][:-1]) * dt),
        "distance_m": distance,
        "energy_kWh": energy,
        "km_per_kWh": km_per_kwh(distance, energy),
        **comfort,
    }
