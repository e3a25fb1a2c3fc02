"""One control step of the host vehicle as the plant sees it.

The simulator never trusts the policy: the command is checked and limited
here (non-finite values, the map's torque limits at the step's mean speed,
the brake limit, brake-over-throttle arbitration, the speed limit) and every
intervention is flagged. The dynamics are the energy-consistent mean-speed
step of :func:`ecoacc_codegen.model.expressions.mean_speed_step`; a stop
within the step ends the motion at rest with the forces that stop it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Models
from ..model import expressions as ex

#: Fixed-point iterations for "force limits at the mean speed" (the limit depends on v+).
LIMIT_ITERATIONS = 4
#: A speed below this after a step is standstill (round-off of a stop that ends the step).
STANDSTILL_SPEED_MPS = 1e-6


@dataclass(frozen=True)
class StepResult:
    """What one step did: the new speed, the applied forces and the energies."""

    speed_next_mps: float
    distance_m: float
    motor_force_N: float
    brake_force_N: float
    moving_time_s: float  # time in motion within the step (< dt when the host stops)
    plant_energy_J: float
    model_energy_J: float
    road_load_N: float  # aerodynamic + rolling + grade force at the mean speed
    limited: bool  # the command was changed to keep it within the plant's limits


def step_vehicle(
    models: Models,
    speed_mps: float,
    motor_force_N: float,
    brake_force_N: float,
    dt_s: float,
    speed_max_mps: float,
) -> StepResult:
    """Apply a (F_m, F_b) command for one step of ``dt_s`` from ``speed_mps``."""
    fm, fb, limited = _sanitise(motor_force_N, brake_force_N, models)
    veh = models.vehicle
    fm_lim = fm
    v_next = speed_mps
    for _ in range(LIMIT_ITERATIONS):
        v_next = float(ex.mean_speed_step(speed_mps, fm_lim - fb, veh, dt_s, ex.NUMPY))
        v_mean = 0.5 * (speed_mps + max(v_next, 0.0))
        fm_lim = _clip_motor(models, fm, v_mean)
    limited |= fm_lim != fm
    fm = fm_lim
    if v_next > speed_max_mps:
        fm = float(ex.net_force_for_speed_N(speed_mps, speed_max_mps, veh, dt_s)) + fb
        v_next, limited = speed_max_mps, True
    moving_time = dt_s
    if v_next < 0.0:
        v_next, fm, fb, moving_time = _stop_within_step(models, speed_mps, fm, fb, dt_s)
    elif v_next < STANDSTILL_SPEED_MPS:
        v_next = 0.0  # a commanded stop at the end of the step, less its round-off
    v_mean = 0.5 * (speed_mps + v_next) if moving_time > 0.0 else 0.0
    # energy while moving; at rest only a holding torque draws (stall losses)
    charged_time = moving_time if moving_time > 0.0 else dt_s
    return StepResult(
        speed_next_mps=v_next,
        distance_m=v_mean * moving_time,
        motor_force_N=fm,
        brake_force_N=fb,
        moving_time_s=moving_time,
        plant_energy_J=models.plant.electric_power_W_scalar(v_mean, fm) * charged_time,
        model_energy_J=float(models.controller.motor_power_W(v_mean, fm)) * charged_time,
        road_load_N=float(ex.road_load_N(v_mean, veh)) if v_mean > 0.0 else 0.0,
        limited=bool(limited),
    )


def step_vehicle_substeps(
    models: Models,
    speed_mps: float,
    motor_force_N: float,
    brake_force_N: float,
    dt_s: float,
    speed_max_mps: float,
    substeps: int,
) -> StepResult:
    """One control period of a held command, integrated in ``substeps`` plant steps.

    The motor limit is re-applied at every sub-step's speed, energies and distances
    add up; the forces reported are the time-weighted means of the applied ones.
    ``substeps = 1`` is :func:`step_vehicle` itself.
    """
    if substeps == 1:
        return step_vehicle(models, speed_mps, motor_force_N, brake_force_N, dt_s, speed_max_mps)
    h = dt_s / substeps
    v = speed_mps
    parts = []
    for _ in range(substeps):
        part = step_vehicle(models, v, motor_force_N, brake_force_N, h, speed_max_mps)
        parts.append(part)
        v = part.speed_next_mps
    distance = sum(p.distance_m for p in parts)
    return StepResult(
        speed_next_mps=v,
        distance_m=distance,
        motor_force_N=sum(p.motor_force_N for p in parts) / substeps,
        brake_force_N=sum(p.brake_force_N for p in parts) / substeps,
        moving_time_s=sum(p.moving_time_s for p in parts),
        plant_energy_J=sum(p.plant_energy_J for p in parts),
        model_energy_J=sum(p.model_energy_J for p in parts),
        road_load_N=sum(p.road_load_N * p.distance_m for p in parts) / distance
        if distance > 0.0
        else 0.0,
        limited=any(p.limited for p in parts),
    )


def _sanitise(fm: float, fb: float, models: Models) -> tuple[float, float, bool]:
    """Non-finite commands become 0; brake in [0, F_b,max]; brake overrides throttle."""
    limited = False
    if not np.isfinite(fm):
        fm, limited = 0.0, True
    if not np.isfinite(fb):
        fb, limited = 0.0, True
    fb_clipped = min(max(fb, 0.0), models.vehicle.brake_force_max_N)
    limited |= fb_clipped != fb
    fb = fb_clipped
    if fm > 0.0 and fb > 0.0:  # F_m F_b <= 0: braking cuts the motor, as a real VCU does
        fm, limited = 0.0, True
    return float(fm), float(fb), limited


def _clip_motor(models: Models, fm: float, speed_mps: float) -> float:
    low, high = models.plant.force_limits_N_scalar(speed_mps)
    return min(max(fm, low), high)


def _stop_within_step(
    models: Models, v: float, fm: float, fb: float, dt_s: float
) -> tuple[float, float, float, float]:
    """The host comes to rest within the step: (0, F_m, F_b, time in motion).

    Brakes and regeneration only hold what it takes to reach rest at the end
    of the step (brake released first). Where road load alone stops the car
    earlier (a creeping host), it coasts to rest in ``m v / F_road(v/2)``.
    At rest a net force below the static road load moves nothing.
    """
    veh = models.vehicle
    if v <= 0.0:
        return 0.0, fm, fb, 0.0
    stop_force = float(ex.net_force_for_speed_N(v, 0.0, veh, dt_s))
    if stop_force > 0.0:
        coast_time = veh.mass_kg * v / float(ex.road_load_N(0.5 * v, veh))
        return 0.0, 0.0, 0.0, coast_time
    deficit = stop_force - (fm - fb)  # > 0: the command brakes harder than needed
    brake = max(fb - deficit, 0.0)
    motor = fm + (deficit - (fb - brake))
    return 0.0, motor, brake, dt_s
