"""The policy interface every controller implements, and the built-in policies.

A policy sees only what a car measures (gap, own speed, front speed, time)
and answers with a net wheel force or with (F_m, F_b). The simulator enforces
the actuator limits; a policy may know the controller model's limits to ask
for sensible commands, but nothing it returns is trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..config import IdmConfig
from ..cycles import DriveCycle
from ..model import Models
from ..model import expressions as ex


@dataclass(frozen=True)
class Observation:
    """What the host measures at the start of a control step."""

    time_s: float
    gap_m: float
    speed_mps: float
    front_speed_mps: float


@dataclass(frozen=True)
class NetForce:
    """A net wheel force ``F = F_m - F_b``; the simulator splits it optimally."""

    force_N: float


@dataclass(frozen=True)
class MotorBrake:
    """Motor wheel force ``F_m`` (negative: regeneration) and friction brake force ``F_b >= 0``."""

    motor_force_N: float
    brake_force_N: float


Action = NetForce | MotorBrake


class Policy(Protocol):
    """A controller: reset before a run, then one action per control step."""

    name: str

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> Action: ...


def net_force_bounds_N(models: Models, speed_mps: float) -> tuple[float, float]:
    """Net wheel force range the controller model allows at this speed."""
    ctrl = models.controller
    low = float(ctrl.force_min_N(speed_mps)) - models.vehicle.brake_force_max_N
    return low, float(ctrl.force_max_N(speed_mps))


def to_motor_brake(models: Models, action: Action, v: float, dt: float) -> tuple[float, float]:
    """(F_m, F_b) of an action; a net force is split optimally at the step's mean speed."""
    if isinstance(action, MotorBrake):
        return float(action.motor_force_N), float(action.brake_force_N)
    if not isinstance(action, NetForce):
        raise TypeError(f"policy returned {type(action).__name__}, not NetForce or MotorBrake")
    force = float(action.force_N)
    if not math.isfinite(force):
        return force, 0.0  # step_vehicle rejects it and counts the violation
    v_next = float(ex.mean_speed_step(v, force, models.vehicle, dt, ex.NUMPY))
    motor, brake = models.controller.split(0.5 * (v + max(v_next, 0.0)), force)
    return float(motor), float(brake)


def limited_motor_brake_N(
    models: Models, speed_mps: float, motor_force_N: float, brake_force_N: float
) -> tuple[float, float]:
    """(F_m, F_b) as the actuators take them (``ecoacc_limit_output``): finite, F_b in
    [0, F_b,max], F_m within the controller model's limits at ``speed_mps``, brake over
    throttle."""
    ctrl = models.controller
    motor = motor_force_N if math.isfinite(motor_force_N) else 0.0
    brake = brake_force_N if math.isfinite(brake_force_N) else 0.0
    brake = min(max(brake, 0.0), models.vehicle.brake_force_max_N)
    motor = min(max(motor, float(ctrl.force_min_N(speed_mps))), float(ctrl.force_max_N(speed_mps)))
    if motor > 0.0 and brake > 0.0:
        motor = 0.0
    return motor, brake


def command_for_speed(
    models: Models, speed_mps: float, next_speed_mps: float, dt_s: float
) -> Action:
    """The command that reaches ``next_speed_mps`` in one mean-speed step.

    The one place that decides what force holds or reaches a speed: the front
    tracker, IDM and the DP, ADP and oracle controllers all ask here. Staying at
    rest asks for no force at all (a held motor torque would draw its stall
    losses and move nothing); the exported C does the same
    (``ecoacc_command_for_speed``).
    """
    if speed_mps <= 0.0 and next_speed_mps <= 0.0:
        return MotorBrake(0.0, 0.0)
    force = ex.net_force_for_speed_N(speed_mps, next_speed_mps, models.vehicle, dt_s)
    return NetForce(float(force))


class IdmPolicy:
    """Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) as the conventional ACC.

    ``a = a_max [1 - (v/v0)^delta - (s*/s)^2]`` with the desired gap
    ``s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))`` and ``dv = v - v_f``; the
    acceleration becomes the net force of one mean-speed step, clipped to the
    controller model's force range.
    """

    name = "idm"

    def __init__(self, params: IdmConfig, models: Models, dt_s: float) -> None:
        self.params = params
        self.models = models
        self.dt_s = dt_s

    def reset(self) -> None:
        """IDM keeps no state."""

    def acceleration_mps2(self, obs: Observation) -> float:
        p = self.params
        v, gap = obs.speed_mps, obs.gap_m
        approach = v - obs.front_speed_mps
        desired_gap = p.min_gap_m + max(
            0.0,
            v * p.time_headway_s
            + v * approach / (2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)),
        )
        interaction = (desired_gap / gap) ** 2 if gap > 0.0 else math.inf
        return p.max_accel_mps2 * (1.0 - (v / p.desired_speed_mps) ** p.exponent - interaction)

    def act(self, obs: Observation) -> Action:
        v = obs.speed_mps
        v_next = max(v + self.acceleration_mps2(obs) * self.dt_s, 0.0)
        command = command_for_speed(self.models, v, v_next, self.dt_s)
        if isinstance(command, NetForce):
            low, high = net_force_bounds_N(self.models, v)
            command = NetForce(float(np.clip(command.force_N, low, high)))
        return command


class FrontTrackingPolicy:
    """The front vehicle's own run: the same car driving the cycle's trace exactly.

    It reads the cycle ahead (it *is* the trace), so it is the reference row,
    not a follower: run it with :func:`~.simulator.simulate_front`.
    """

    name = "front"

    def __init__(self, cycle: DriveCycle, models: Models, dt_s: float) -> None:
        self.cycle = cycle
        self.models = models
        self.dt_s = dt_s

    def reset(self) -> None:
        """No state: the target is read from the trace."""

    def act(self, obs: Observation) -> Action:
        target = float(self.cycle.speed_at(obs.time_s + self.dt_s))
        return command_for_speed(self.models, obs.speed_mps, target, self.dt_s)
