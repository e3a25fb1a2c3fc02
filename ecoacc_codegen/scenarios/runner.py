"""The scenario runner: the plant driven truthfully, the controller fed what a sensor measures.

Each control step the runner applies the events due, takes the true gap to the actual
front car (collisions are judged on it), makes the measurement (bias, seeded Gaussian
noise, the measurement delay, the target's validity), asks the controller, and applies
the command after the actuator delay. A controller that takes a validity flag
(:class:`ValidityAwarePolicy`, the exported C step) is told when the target is not valid;
any other controller is not asked then: the runner holds the host's speed (zero
acceleration, inside every comfort limit), the "target lost" behaviour of docs/scenarios.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..model import Models
from ..simulation.metrics import (
    CLOSING_MIN_SPEED_MPS,
    J_PER_KWH,
    TIME_GAP_MIN_SPEED_MPS,
    comfort_metrics,
    km_per_kwh,
)
from ..simulation.policy import Action, Observation, Policy, command_for_speed, net_force_bounds_N
from ..simulation.simulator import plant_step
from .avoidability import (
    brake_avoidable,
    combine_verdicts,
    cut_in_avoidable,
    standstill_margin_holds,
)
from .spec import GRID_TOLERANCE_S, Event, Scenario


class ValidityAwarePolicy(Protocol):
    """A controller that can be told the target is not valid (the exported C step)."""

    name: str

    def reset(self) -> None: ...

    def act_measured(self, obs: Observation, valid: bool) -> Action: ...


@dataclass
class FrontCar:
    """The car ahead: its position (the host starts at 0) and how it drives."""

    position_m: float
    speed_mps: float
    mode: str = "trace"  # "trace" (the trace plus offset), "constant" or "brake"
    offset_mps: float = 0.0  # mode "trace": its speed is the trace's plus this
    decel_mps2: float = 0.0  # mode "brake"
    floor_mps: float = 0.0  # mode "brake": down to this speed, then held

    def advance(self, trace_next_mps: float, dt_s: float) -> None:
        """One control step: the new speed and the distance driven (exact for braking)."""
        v = self.speed_mps
        if self.mode == "brake":
            nxt = max(v - self.decel_mps2 * dt_s, self.floor_mps)
            t_brake = (v - nxt) / self.decel_mps2
            self.position_m += 0.5 * (v + nxt) * t_brake + nxt * (dt_s - t_brake)
        else:
            nxt = self.speed_mps if self.mode == "constant" else trace_next_mps + self.offset_mps
            nxt = max(nxt, 0.0)
            self.position_m += 0.5 * (v + nxt) * dt_s
        self.speed_mps = nxt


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


class _Measurement:
    """Bias, seeded noise and the measurement delay (whole steps)."""

    def __init__(self, scenario: Scenario, delay_steps: int) -> None:
        self.noise = scenario.noise
        self.rng = np.random.default_rng(self.noise.seed)
        self.queue: deque[tuple[float, float, bool]] = deque(maxlen=delay_steps + 1)
        self.last = (math.nan, math.nan)

    def measure(
        self, gap_m: float, front_speed_mps: float, valid: bool
    ) -> tuple[float, float, bool]:
        """What the controller sees this step: (gap, front speed, valid); an invalid sample
        repeats the last valid values."""
        n = self.noise
        e_gap, e_speed = self.rng.standard_normal(2)  # drawn every step: one stream per seed
        if valid:
            speed = front_speed_mps + n.front_speed_bias_mps + n.front_speed_std_mps * e_speed
            self.last = (gap_m + n.gap_bias_m + n.gap_std_m * e_gap, max(speed, 0.0))
        self.queue.append((*self.last, valid))
        return self.queue[0]


def config_knowing_delays(config: Config, scenario: Scenario) -> Config:
    """``config`` with its safety check told the scenario's delays (they are the car's: its
    sensor's latency and its actuator's lag), where the profile has a check and the
    scenario's delays exceed the check's own."""
    c = config.constraints
    if c.safety_front_decel_mps2 <= 0.0:
        return config
    known = dataclasses.replace(
        c,
        safety_measurement_delay_s=max(c.safety_measurement_delay_s, scenario.measurement_delay_s),
        safety_actuator_delay_s=max(c.safety_actuator_delay_s, scenario.actuator_delay_s),
    )
    return config if known == c else dataclasses.replace(config, constraints=known)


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
    trace = scenario.trace.resample(dt)
    meas_steps, act_steps = scenario.delay_steps(dt)
    measurement = _Measurement(scenario, meas_steps)
    actions: deque[tuple[Action | None, bool]] = deque(
        [(None, False)] * act_steps, maxlen=act_steps + 1
    )
    v = scenario.initial_speed_mps
    v = float(trace.speed_mps[0]) if v is None else v
    gap0 = sim.initial_gap_m if scenario.initial_gap_m is None else scenario.initial_gap_m
    front: FrontCar | None = FrontCar(gap0, float(trace.speed_mps[0]))
    x = 0.0
    dropout_until_s = -math.inf
    pending = list(scenario.events)
    verdicts: list[bool | None] = []
    log: dict[str, list[Any]] = {key: [] for key in _LOG_KEYS}
    was_valid, collision_at = True, None
    policy.reset()
    n = trace.time_s.size
    for k in range(n):
        t = float(trace.time_s[k])
        while pending and pending[0].time_s <= t - float(trace.time_s[0]) + GRID_TOLERANCE_S:
            event = pending.pop(0)
            if event.kind == "dropout":
                dropout_until_s = t + event.duration_s
                continue
            front, verdict = _apply(event, front, x, v, trace, k, models)
            verdicts.append(_with_sensor_margin(verdict, front, scenario, config))
        gap = front.position_m - x if front is not None else math.nan
        vf = front.speed_mps if front is not None else math.nan
        truly_valid = front is not None and t + GRID_TOLERANCE_S >= dropout_until_s
        m_gap, m_vf, valid = measurement.measure(gap, vf, truly_valid)
        _log(log, t, gap, v, vf, m_gap, m_vf, valid, x)
        if front is not None and gap <= 0.0:
            collision_at = (t, _closing_before_mps(log, v - vf))
            break
        if k == n - 1:
            break
        if valid and not was_valid and hasattr(policy, "forget_speed"):
            policy.forget_speed()  # the command layer's jerk state skipped the lost steps
        was_valid = valid
        actions.append(_command(policy, Observation(t, m_gap, v, m_vf), valid))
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
        if front is not None:
            front.advance(float(trace.speed_mps[min(k + 1, n - 1)]), dt)
    trajectory = {key: np.asarray(values) for key, values in log.items()}
    metrics = scenario_metrics(trajectory, config, collision_at)
    metrics["avoidable"] = combine_verdicts(verdicts)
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


def _apply(
    event: Event,
    front: FrontCar | None,
    host_x_m: float,
    host_v_mps: float,
    trace: DriveCycle,
    k: int,
    models: Models,
) -> tuple[FrontCar | None, bool | None]:
    """The front car after a cut-in, cut-out or brake event, and whether the physics lets
    the host avoid a collision from here (None: unknown)."""
    trace_now = float(trace.speed_mps[k])
    if event.kind == "brake":
        if front is None:
            return None, True
        front.mode, front.decel_mps2 = "brake", event.decel_mps2
        front.floor_mps = min(event.to_speed_mps, front.speed_mps)
        gap = front.position_m - host_x_m
        verdict = brake_avoidable(
            gap,
            host_v_mps,
            front.speed_mps,
            event.decel_mps2,
            front.floor_mps,
            hardest_decel_mps2(models, host_v_mps),
        )
        return front, verdict
    if event.kind == "cut_out" and event.gap_m is None:
        return None, True
    speed = float(event.speed_mps)
    if event.ttc_s is not None:
        closing = host_v_mps - speed
        gap = event.ttc_s * (closing if closing > 0.0 else host_v_mps)
    else:
        gap = float(event.gap_m)
    car = FrontCar(host_x_m + gap, speed, "constant" if event.then == "constant" else "trace")
    car.offset_mps = speed - trace_now
    return car, cut_in_avoidable(gap, host_v_mps, speed)


def _with_sensor_margin(
    verdict: bool | None, front: FrontCar | None, scenario: Scenario, config: Config
) -> bool | None:
    """An event's verdict, False where it leaves a standing car ahead and the gap reads long
    by more than the margin the controllers keep (:func:`standstill_margin_holds`)."""
    stops = front is not None and (
        front.speed_mps <= 0.0 or (front.mode == "brake" and front.floor_mps <= 0.0)
    )
    c = config.constraints
    bias_m = scenario.noise.gap_bias_m
    if stops and not standstill_margin_holds(bias_m, c.standstill_gap_m, c.safety_gap_error_m):
        return False
    return verdict


def _closing_before_mps(log: dict[str, list[Any]], closing_now_mps: float) -> float:
    """The closing speed at the last sample before the contact (the contact lies between)."""
    if len(log["gap_m"]) < 2 or not math.isfinite(log["gap_m"][-2]):
        return closing_now_mps
    return log["speed_mps"][-2] - log["front_speed_mps"][-2]


def hardest_decel_mps2(models: Models, speed_mps: float) -> float:
    """The car's hardest deceleration at a speed: its lowest net force over its mass."""
    low_N, _ = net_force_bounds_N(models, speed_mps)
    return -low_N / models.vehicle.mass_kg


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
