"""The exported step functions' behaviour in Python: the reference for the golden data.

The C step sanitises its inputs, runs the policy and limits the command; here
the same sanitising and limits wrap the toolkit's own Python policies (run on
the table exactly as exported), so the golden outputs are the Python
controllers' decisions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..dp.moves import measured_gap_max_m
from ..model import Models
from ..simulation.comfort import ComfortLimitedPolicy, with_comfort_limits
from ..simulation.policy import (
    NetForce,
    Observation,
    Policy,
    command_for_speed,
    limited_motor_brake_N,
    to_motor_brake,
)
from ..step_api import FALLBACK_DECEL_MPS2, Status, step_inputs, step_outputs


@dataclass(frozen=True)
class StepInput:
    """ecoacc_input_t: the fields of step_api.step_inputs(), in order."""

    gap_m: float
    speed_mps: float
    front_speed_mps: float
    valid: int = 1


@dataclass(frozen=True)
class StepOutput:
    """ecoacc_output_t: the fields of step_api.step_outputs(), in order."""

    motor_force_N: float
    brake_force_N: float
    status: int


def sanitise(x: StepInput, config: Config) -> tuple[tuple[float, float, float] | None, int]:
    """(gap, speed, front speed) clamped, or None when the input is unusable; the status."""
    values = (x.gap_m, x.speed_mps, x.front_speed_mps)
    if x.valid != 1 or not all(math.isfinite(v) for v in values):
        return None, int(Status.INPUT_INVALID)
    c = config.constraints
    highs = (measured_gap_max_m(c), c.speed_max_mps, c.speed_max_mps)
    clamped = tuple(min(max(v, 0.0), h) for v, h in zip(values, highs, strict=True))
    return clamped, (int(Status.INPUT_CLAMPED) if clamped != values else 0)


def limit_output(
    models: Models, speed_mps: float, fm: float, fb: float
) -> tuple[float, float, int]:
    """ecoacc_limit_output: finite, F_b in [0, F_b,max], F_m within limits at v, brake wins."""
    motor, brake = limited_motor_brake_N(models, speed_mps, fm, fb)
    changed = motor != fm or brake != fb
    return motor, brake, int(Status.OUTPUT_LIMITED) if changed else 0


def target_lost(models: Models, config: Config, x: StepInput) -> tuple[float, float, int]:
    """ecoacc_target_lost_command: no usable target, the host's own speed held (the
    fallback where that speed is not finite)."""
    if not math.isfinite(x.speed_mps):
        return fallback(models, config, x)
    v = min(max(x.speed_mps, 0.0), config.constraints.speed_max_mps)
    dt = config.simulation.time_step_s
    fm, fb = to_motor_brake(models, command_for_speed(models, v, v, dt), v, dt)
    return limit_output(models, v, fm, fb)


def fallback(models: Models, config: Config, x: StepInput) -> tuple[float, float, int]:
    v = x.speed_mps if math.isfinite(x.speed_mps) else 0.0
    v = min(max(v, 0.0), config.constraints.speed_max_mps)
    if v <= 0.0:
        fm, fb = 0.0, 0.0
    else:
        force = -models.vehicle.mass_kg * FALLBACK_DECEL_MPS2
        fm, fb = _split_force(models, config, v, force)
    return limit_output(models, v, fm, fb)


def _split_force(models: Models, config: Config, v: float, force: float) -> tuple[float, float]:
    return to_motor_brake(models, NetForce(force), v, config.simulation.time_step_s)


class ReferenceStep:
    """A Python policy behind the exported step function's input and output checks, held to
    the profile's comfort limits as the C is (their state restarts at an invalid input)."""

    def __init__(self, policy: Policy, models: Models, config: Config, resets_on_invalid: bool):
        dt = config.simulation.time_step_s
        self.policy = with_comfort_limits(policy, models, config.constraints, dt)
        self.models, self.config = models, config
        self.resets_on_invalid = resets_on_invalid
        self.policy.reset()

    def reset(self) -> None:
        self.policy.reset()

    def step(self, x: StepInput) -> StepOutput:
        measured, status = sanitise(x, self.config)
        if measured is None:
            if self.resets_on_invalid:
                self.policy.reset()
            if isinstance(self.policy, ComfortLimitedPolicy):
                self.policy.forget_speed()
            fm, fb, limited = target_lost(self.models, self.config, x)
            return StepOutput(fm, fb, status | limited)
        gap, v, vf = measured
        action = self.policy.act(Observation(0.0, gap, v, vf))
        fm, fb = to_motor_brake(self.models, action, v, self.config.simulation.time_step_s)
        fm, fb, limited = limit_output(self.models, v, fm, fb)
        status |= limited | self._no_feasible_flag()
        return StepOutput(fm, fb, status)

    def _no_feasible_flag(self) -> int:
        return int(Status.NO_FEASIBLE) if getattr(self.policy, "last_step_infeasible", False) else 0


def as_inputs(rows: np.ndarray) -> list[StepInput]:
    """One StepInput per row of input values (the order of step_api.step_inputs())."""
    signals = step_inputs()
    return [
        StepInput(*(float(v) if s.is_real else int(v) for s, v in zip(signals, r, strict=True)))
        for r in rows
    ]


def output_values(y: StepOutput) -> list[float | int]:
    """The output's values in the order of step_api.step_outputs()."""
    return [getattr(y, s.name) for s in step_outputs()]
