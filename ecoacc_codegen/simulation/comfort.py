"""The command layer of a constraint profile: comfort limits and the safety check.

``[constraints]`` declares them (a 0 leaves a limit to the car's force limits, and a
``safety_front_decel_mps2`` of 0 switches the check off, as in the paper); ``builtin:road``
sets them in the spirit of ISO 15622 (docs/profiles.md). The acceleration and
deceleration limits bound every move: the DP's move set, the oracle and the look-ahead
candidates (through :func:`comfort_feasible`). The braking jerk needs the last
acceleration, which no table holds: it is a rate limit on the command. The safety check
(:func:`safe_next_speed_mps`) caps every command at the fastest next speed from which the
host can still stop behind a front car that brakes now. Both run as one layer around any
controller (:class:`ComfortLimitedPolicy`); braking harder than the comfort limits is left
to the safety check and the controllers' own fallbacks, and is flagged.

Accelerations are the mean over a control step, ``(v+ - v) / dt``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import ConstraintsConfig
from ..model import Models
from ..model import expressions as ex
from .policy import (
    Action,
    MotorBrake,
    NetForce,
    Observation,
    Policy,
    command_for_speed,
    limited_motor_brake_N,
    to_motor_brake,
)

#: Slack on the limits, so a move exactly at a limit stays inside it after rounding.
LIMIT_TOLERANCE_MPS2 = 1e-9


#: The [constraints] keys of the comfort limits (0 switches each off).
COMFORT_KEYS = (
    "accel_max_mps2",
    "decel_max_mps2",
    "decel_max_low_speed_mps2",
    "jerk_max_mps3",
    "jerk_max_low_speed_mps3",
)


def gap_margin_m(constraints: ConstraintsConfig, speed_mps: np.ndarray) -> np.ndarray:
    """The gap a state must exceed: ``d0 + t_h v`` (the paper's d > 0 when both are 0)."""
    return constraints.standstill_gap_m + constraints.time_gap_s * np.asarray(speed_mps)


def accel_limit_mps2(constraints: ConstraintsConfig) -> float:
    """The largest comfort acceleration (inf: none)."""
    a = constraints.accel_max_mps2
    return a if a > 0.0 else math.inf


def decel_limits_mps2(constraints: ConstraintsConfig) -> tuple[float, float]:
    """The largest comfort deceleration (at or above ``low_speed_mps``, below it; inf: none)."""
    c = constraints
    high = c.decel_max_mps2 if c.decel_max_mps2 > 0.0 else math.inf
    low = c.decel_max_low_speed_mps2 if c.decel_max_low_speed_mps2 > 0.0 else high
    return high, low


def decel_limit_mps2(constraints: ConstraintsConfig, speed_mps: np.ndarray) -> np.ndarray:
    """The largest comfort deceleration at each speed (inf: none)."""
    high, low = decel_limits_mps2(constraints)
    return np.where(np.asarray(speed_mps, float) < constraints.low_speed_mps, low, high)


def braking_jerk_limit_mps3(constraints: ConstraintsConfig, speed_mps: float) -> float:
    """The largest braking jerk at a speed: the low-speed value at or below ``low_speed_mps``,
    ``jerk_max_mps3`` at or above ``high_speed_mps``, linear between (inf: none)."""
    c = constraints
    if c.jerk_max_mps3 <= 0.0:
        return math.inf
    share = (speed_mps - c.low_speed_mps) / (c.high_speed_mps - c.low_speed_mps)
    share = min(max(share, 0.0), 1.0)
    return c.jerk_max_low_speed_mps3 + share * (c.jerk_max_mps3 - c.jerk_max_low_speed_mps3)


def has_comfort_limits(constraints: ConstraintsConfig) -> bool:
    """Whether the profile limits acceleration, deceleration or jerk at all."""
    return any(getattr(constraints, key) > 0.0 for key in COMFORT_KEYS)


def has_command_layer(constraints: ConstraintsConfig) -> bool:
    """Whether every command passes the layer: comfort limits or the safety check."""
    return has_comfort_limits(constraints) or constraints.safety_front_decel_mps2 > 0.0


def safety_standstill_gap_m(constraints: ConstraintsConfig, dt_s: float) -> float:
    """The gap the safety check's stop leaves, as the sensor reads it: the gap's error bound
    beyond the profile's ``d0``, and beyond ``a_h dt^2 / 8`` (the most the host's whole-step
    speed targets travel beyond ``v^2 / 2a_h`` while it stops) where that is larger."""
    c = constraints
    slack_m = c.safety_host_decel_mps2 * dt_s * dt_s / 8.0
    return max(c.standstill_gap_m, slack_m) + c.safety_gap_error_m


def safe_next_speed_mps(
    constraints: ConstraintsConfig,
    gap_m: float,
    speed_mps: float,
    front_speed_mps: float,
    dt_s: float,
    travelled_m: float = 0.0,
) -> float:
    """The fastest next speed ``v1`` from which the host still stops at least
    :func:`safety_standstill_gap_m` behind the front car if it brakes at
    ``safety_front_decel_mps2`` from the moment the gap and front speed were measured: with
    the host having driven ``travelled_m`` since then (the delays), reacting
    ``safety_reaction_s`` after the step, then braking at ``safety_host_decel_mps2``,
    ``gap - s + vf^2 / 2a_f - (v + v1) dt / 2 - v1 t_r - v1^2 / 2a_h >= d_stop``
    (inf: no check; 0: no next speed passes, brake hardest)."""
    c = constraints
    if c.safety_front_decel_mps2 <= 0.0:
        return math.inf
    a = 1.0 / (2.0 * c.safety_host_decel_mps2)
    b = 0.5 * dt_s + c.safety_reaction_s
    room_m = (
        gap_m
        - travelled_m
        + front_speed_mps * front_speed_mps / (2.0 * c.safety_front_decel_mps2)
        - 0.5 * speed_mps * dt_s
        - safety_standstill_gap_m(c, dt_s)
    )
    if room_m <= 0.0:
        return 0.0
    return (math.sqrt(b * b + 4.0 * a * room_m) - b) / (2.0 * a)


def without_safety_check(constraints: ConstraintsConfig) -> ConstraintsConfig:
    """The same constraints with the safety check off."""
    return dataclasses.replace(constraints, safety_front_decel_mps2=0.0)


def without_comfort(constraints: ConstraintsConfig) -> ConstraintsConfig:
    """The same constraints with the comfort limits off: what the car itself can do."""
    return dataclasses.replace(constraints, **dict.fromkeys(COMFORT_KEYS, 0.0))


def comfort_feasible(
    constraints: ConstraintsConfig, speed_mps: np.ndarray, next_speed_mps: np.ndarray, dt_s: float
) -> np.ndarray:
    """Whether each move ``v -> v+`` keeps the acceleration and deceleration limits."""
    v, v_next = np.broadcast_arrays(np.asarray(speed_mps, float), np.asarray(next_speed_mps, float))
    accel = (v_next - v) / dt_s
    return (accel <= accel_limit_mps2(constraints) + LIMIT_TOLERANCE_MPS2) & (
        -accel <= decel_limit_mps2(constraints, v) + LIMIT_TOLERANCE_MPS2
    )


def needs_hard_brake(
    constraints: ConstraintsConfig, gap_m: float, speed_mps: float, front_speed_mps: float
) -> bool:
    """Whether comfort braking would not do: the host closes in and braking at the comfort
    deceleration would still take the gap into the margin ``d0 + t_h v`` with the front car
    holding its speed."""
    closing_mps = speed_mps - front_speed_mps
    if closing_mps <= 0.0:
        return False
    decel = float(decel_limit_mps2(constraints, speed_mps))
    if not math.isfinite(decel):
        return False
    travel_m = closing_mps * closing_mps / (2.0 * decel)  # the gap lost till the speeds match
    return gap_m - travel_m <= float(gap_margin_m(constraints, front_speed_mps))


@dataclass
class ComfortLimiter:
    """The comfort limits as bounds on the next speed, with the braking-jerk state.

    ``bounds`` gives the range of next speeds the limits allow from the current speed;
    ``observe`` records the speed reached, from which the last acceleration follows.
    The braking jerk bounds how fast the deceleration grows: ``a >= min(a_last, 0) - J dt``.
    """

    constraints: ConstraintsConfig
    dt_s: float
    last_speed_mps: float | None = None
    last_accel_mps2: float = 0.0

    def reset(self) -> None:
        self.last_speed_mps, self.last_accel_mps2 = None, 0.0

    def observe(self, speed_mps: float) -> None:
        """The speed measured at the start of a step (call once per step, before bounds)."""
        if self.last_speed_mps is not None:
            self.last_accel_mps2 = (speed_mps - self.last_speed_mps) / self.dt_s
        self.last_speed_mps = speed_mps

    def lowest_accel_mps2(self, speed_mps: float) -> float:
        """The hardest braking the deceleration and jerk limits allow this step."""
        decel = float(decel_limit_mps2(self.constraints, speed_mps))
        jerk = braking_jerk_limit_mps3(self.constraints, speed_mps)
        jerk_floor = min(self.last_accel_mps2, 0.0) - jerk * self.dt_s
        return max(-decel, jerk_floor)

    def bounds(self, speed_mps: float) -> tuple[float, float]:
        """(slowest, fastest) next speed the comfort limits allow (never below 0)."""
        low = speed_mps + self.lowest_accel_mps2(speed_mps) * self.dt_s
        high = speed_mps + accel_limit_mps2(self.constraints) * self.dt_s
        return max(low, 0.0), high


def delay_steps(constraints: ConstraintsConfig, dt_s: float) -> tuple[int, int]:
    """The safety check's (measurement, actuator) delays in control steps (none without
    the check)."""
    c = constraints
    if c.safety_front_decel_mps2 <= 0.0:
        return 0, 0
    return (
        round(c.safety_measurement_delay_s / dt_s),
        round(c.safety_actuator_delay_s / dt_s),
    )


class DelayPrediction:
    """What the delays hide from the safety check, from the host's own speeds.

    The measurements are ``measurement_steps`` old: the host has driven the trapezoids of
    its last speeds since. A command acts ``actuator_steps`` late: until then the host
    follows the commands already sent, whose next speeds are kept here; the new command
    starts from the last of them. Before enough speeds are known, a missing past step
    counts at the highest speed seen and the commands not yet sent hold the speed.
    """

    def __init__(self, measurement_steps: int, actuator_steps: int, dt_s: float) -> None:
        self.dt_s = dt_s
        self.past_mps: deque[float] = deque(maxlen=measurement_steps + 2)
        self.last_gap_m = math.nan
        self.sent_mps: deque[float] = deque(maxlen=actuator_steps)
        self.measurement_steps, self.actuator_steps = measurement_steps, actuator_steps

    def reset(self) -> None:
        self.past_mps.clear()
        self.sent_mps.clear()
        self.last_gap_m = math.nan

    def observe(self, speed_mps: float) -> None:
        """The speed at the start of this step (call once per step)."""
        self.past_mps.append(speed_mps)

    def plausible_front_speed_mps(self, gap_m: float, front_speed_mps: float) -> float:
        """The measured front speed, or the lower one the gap's change since the last
        measurement implies (the host's mean speed over that step plus the gap's rate): a
        biased range rate cannot hide a front car that stopped. Call once per step."""
        last_gap_m, self.last_gap_m = self.last_gap_m, gap_m
        k = self.measurement_steps
        if not math.isfinite(last_gap_m) or len(self.past_mps) < k + 2:
            return front_speed_mps
        host_mps = 0.5 * (self.past_mps[-k - 2] + self.past_mps[-k - 1])
        implied_mps = max(host_mps + (gap_m - last_gap_m) / self.dt_s, 0.0)
        return min(front_speed_mps, implied_mps)

    def start_speed_mps(self, speed_mps: float) -> float:
        """The host's speed when a command sent now starts to act."""
        missing = self.actuator_steps - len(self.sent_mps)
        return speed_mps if missing > 0 or not self.sent_mps else self.sent_mps[-1]

    def travelled_m(self, speed_mps: float) -> float:
        """The distance from the measurement's moment to the moment a command sent now acts."""
        past = list(self.past_mps)[-self.measurement_steps - 1 :] or [speed_mps]
        driven = sum(0.5 * (a + b) for a, b in itertools.pairwise(past))
        driven += (self.measurement_steps - (len(past) - 1)) * max(past)
        ahead = [speed_mps, *self.sent_mps]
        ahead += [ahead[-1]] * (self.actuator_steps - len(self.sent_mps))
        driven += sum(0.5 * (a + b) for a, b in itertools.pairwise(ahead))
        return driven * self.dt_s

    def send(self, next_speed_mps: float) -> None:
        """The next speed the command sent now asks for."""
        if self.actuator_steps > 0:
            self.sent_mps.append(next_speed_mps)


class CommandLayer:
    """The profile's command layer for one vehicle (its braking-jerk state included).

    1. The safety check caps the next speed at :func:`safe_next_speed_mps` (flagged).
    2. The comfort limits keep it within :meth:`ComfortLimiter.bounds`, except where the step
       is flagged (by the safety check or by the controller itself) or
       :func:`needs_hard_brake` finds that comfort braking would not do: then it brakes as
       asked, flagged. Nor do they raise a next speed above the check's cap: a controller
       that brakes harder than comfort allows but not as hard as the check asks is braked
       at the cap, flagged.
    """

    def __init__(self, models: Models, constraints: ConstraintsConfig, dt_s: float):
        self.models, self.constraints = models, constraints
        self.limiter = ComfortLimiter(constraints, dt_s)
        self.comfort = has_comfort_limits(constraints)
        self.delays = DelayPrediction(*delay_steps(constraints, dt_s), dt_s)
        self.checks_safety = constraints.safety_front_decel_mps2 > 0.0

    def reset(self) -> None:
        self.limiter.reset()
        self.delays.reset()

    def apply(self, obs: Observation, action: Action, flagged: bool) -> tuple[Action, bool]:
        """(the command the layer lets through, whether the step is flagged); call once per
        step with the controller's command and its own flag. With an actuator delay the
        command is judged from the speed at which it will act."""
        v_now = max(obs.speed_mps, 0.0)
        self.delays.observe(v_now)
        seen = obs
        if self.checks_safety:
            seen = dataclasses.replace(
                obs,
                front_speed_mps=self.delays.plausible_front_speed_mps(
                    obs.gap_m, obs.front_speed_mps
                ),
            )
        v = self.delays.start_speed_mps(v_now)
        self.limiter.observe(v)
        force = action.force_N if isinstance(action, NetForce) else None
        if isinstance(action, MotorBrake):
            force = action.motor_force_N - action.brake_force_N
        if force is None or not math.isfinite(force):
            return action, flagged  # the simulator rejects it and counts the violation
        force = self.delivered_force_N(action, v_now)
        dt = self.limiter.dt_s
        wanted = max(float(ex.mean_speed_step(v, force, self.models.vehicle, dt, ex.NUMPY)), 0.0)
        travelled = self.delays.travelled_m(v_now)
        limited, flagged = self._limited(seen, v, wanted, flagged, travelled)
        self.delays.send(wanted if limited is None else limited)
        if limited is None:
            return action, flagged
        return command_for_speed(self.models, v, limited, dt), flagged

    def delivered_force_N(self, action: NetForce | MotorBrake, speed_mps: float) -> float:
        """The net force of a command as the actuators take it at ``speed_mps``: a net force
        split as the simulator splits it, then limited as ``ecoacc_limit_output`` limits it
        (a regeneration beyond the motor's limit brakes less than asked)."""
        motor, brake = to_motor_brake(self.models, action, speed_mps, self.limiter.dt_s)
        motor, brake = limited_motor_brake_N(self.models, speed_mps, motor, brake)
        return motor - brake

    def _limited(
        self, obs: Observation, v: float, wanted: float, flagged: bool, travelled_m: float
    ) -> tuple[float | None, bool]:
        """(the next speed in place of ``wanted``, None where it stands; the flag)."""
        dt = self.limiter.dt_s
        safe = safe_next_speed_mps(
            self.constraints, obs.gap_m, v, obs.front_speed_mps, dt, travelled_m
        )
        capped = wanted > safe
        next_mps = safe if capped else wanted
        flagged = flagged or capped
        if self.comfort:
            low, high = self.limiter.bounds(v)
            hard = next_mps < low and (
                flagged or needs_hard_brake(self.constraints, obs.gap_m, v, obs.front_speed_mps)
            )
            flagged = flagged or hard
            inside = low - LIMIT_TOLERANCE_MPS2 <= next_mps <= high + LIMIT_TOLERANCE_MPS2
            if not (hard or inside):
                next_mps, capped = min(max(next_mps, low), high), True
                if next_mps > safe:  # comfort braking would undo the check: brake as it asks
                    next_mps, flagged = safe, True
        return (next_mps if capped else None), flagged


class ComfortLimitedPolicy:
    """Any controller's commands through the profile's :class:`CommandLayer`; a flagged step
    sets ``last_step_infeasible``. Other attributes are the wrapped controller's."""

    def __init__(self, policy: Policy, models: Models, constraints: ConstraintsConfig, dt_s: float):
        self.policy = policy
        self.layer = CommandLayer(models, constraints, dt_s)
        self.name = policy.name
        self.last_step_infeasible = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.policy.reset()
        self.layer.reset()
        self.last_step_infeasible = False

    def forget_speed(self) -> None:
        """Restart the braking-jerk state (after an input the step could not use)."""
        self.layer.reset()

    def act(self, obs: Observation) -> Action:
        action = self.policy.act(obs)
        flagged = bool(getattr(self.policy, "last_step_infeasible", False))
        action, self.last_step_infeasible = self.layer.apply(obs, action, flagged)
        return action


def with_comfort_limits(
    policy: Policy, models: Models, constraints: ConstraintsConfig, dt_s: float
) -> Policy:
    """``policy`` through the profile's command layer (itself on a profile without one)."""
    if not has_command_layer(constraints):
        return policy
    return ComfortLimitedPolicy(policy, models, constraints, dt_s)
