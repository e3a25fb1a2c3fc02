"""The model's equations, written once for numpy arrays and CasADi symbols alike.

Each function takes its numeric backend ``xp`` (:data:`NUMPY` or :data:`CASADI`)
for the few operations that differ (min, max, sqrt, select); arithmetic is
shared. numpy gives fast vectorised evaluation (simulation, DP), CasADi gives
derivatives for optimisation and C code from the very same expression.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..config import VehicleConfig

#: Speeds below this are treated as this in ``c1 / v`` terms, to keep them finite.
SPEED_EPS_MPS = 1e-3


@dataclass(frozen=True)
class Backend:
    """The operations whose spelling differs between numpy and CasADi."""

    fmin: Any
    fmax: Any
    sqrt: Any
    where: Any  # where(condition, if_true, if_false)


NUMPY = Backend(np.fmin, np.fmax, np.sqrt, np.where)
CASADI = Backend(ca.fmin, ca.fmax, ca.sqrt, ca.if_else)


def road_load_N(v: Any, veh: VehicleConfig) -> Any:
    """Aerodynamic drag plus grade and rolling resistance at speed ``v`` (m/s), in N."""
    aero = 0.5 * veh.air_density_kgpm3 * veh.drag_coefficient * veh.frontal_area_m2 * v**2
    return aero + static_road_load_N(veh)


def static_road_load_N(veh: VehicleConfig) -> float:
    grade = np.sin(veh.slope_rad) + veh.rolling_resistance * np.cos(veh.slope_rad)
    return float(veh.mass_kg * veh.gravity_mps2 * grade)


def mean_speed_step(v: Any, force_N: Any, veh: VehicleConfig, dt_s: float, xp: Backend) -> Any:
    """Speed after one step of constant net wheel force, road load at the mean speed.

    Solves ``m (v+ - v) / dt = F - F_road((v + v+) / 2)`` for ``v+`` in closed
    form. With the travelled distance ``(v + v+) / 2 * dt`` this conserves
    energy exactly: ``F dx = dKE + F_road dx`` (explicit Euler does not, and
    an optimiser exploits the difference). The result may be negative: the
    caller decides what a stop within the step means.
    """
    a = 0.5 * veh.air_density_kgpm3 * veh.drag_coefficient * veh.frontal_area_m2
    quad = a / 4.0
    lin = veh.mass_kg / dt_s + a * v
    const = a * v**2 + static_road_load_N(veh) - force_N
    disc = xp.fmax(lin**2 - 4.0 * quad * const, 0.0)
    # -2c / (b + sqrt(b^2 - 4ac)): the root near dv = 0, free of cancellation
    return v - 2.0 * const / (lin + xp.sqrt(disc))


def net_force_for_speed_N(v: Any, v_next: Any, veh: VehicleConfig, dt_s: float) -> Any:
    """The constant net wheel force that takes ``v`` to ``v_next`` in one mean-speed step."""
    return veh.mass_kg * (v_next - v) / dt_s + road_load_N(0.5 * (v + v_next), veh)


def motor_power_W(v: Any, motor_force_N: Any, c: Any) -> Any:
    """The paper's controller model P_mot(v, F_m), eq. (reg), in W.

    ``c1 v + c2 v^3 + c3 v^5 + c4 v F_m + c5 v F_m^2 + c6 v^3 F_m``
    """
    f = motor_force_N
    v3 = v * v * v  # products, not **: a vector library's pow differs from machine to machine
    return (
        c[0] * v + c[1] * v3 + c[2] * v3 * v * v + c[3] * v * f + c[4] * v * f * f + c[5] * v3 * f
    )


def motor_force_max_N(v: Any, f_bar_N: float, c0: float, c1: float, xp: Backend) -> Any:
    """``F_m,max(v) = min(F_bar, c0 + c1 / v)`` (paper eq. limf)."""
    return xp.fmin(f_bar_N, c0 + c1 / xp.fmax(v, SPEED_EPS_MPS))


def motor_force_min_N(v: Any, f_bar_N: float, c0: float, c1: float, xp: Backend) -> Any:
    """``F_m,min(v) = max(-F_bar, -c0 - c1 / v)`` (paper eq. limf, symmetric)."""
    return -motor_force_max_N(v, f_bar_N, c0, c1, xp)


def optimal_split(
    v: Any, net_force_N: Any, c: Any, force_min_N: Any, xp: Backend
) -> tuple[Any, Any]:
    """The cheapest (F_m, F_b) with F_m - F_b = F and F_m F_b <= 0 under P_mot.

    F >= 0: all motor. F < 0: F_m minimises P_mot(v, .) over
    [max(F, F_m,min(v)), 0], which is a quadratic in F_m with its vertex at
    ``-(c4 + c6 v^2) / (2 c5)`` (c5 > 0 is required of the fit); the friction
    brake takes the rest, F_b = F_m - F >= 0. At rest (``v <= 0``) the friction
    brake takes all of it: P_mot is 0 there for any F_m, but a motor torque at
    standstill recovers nothing and the plant charges its stall losses.
    """
    vertex = -(c[3] + c[5] * v**2) / (2.0 * c[4])
    lower = xp.fmax(net_force_N, force_min_N)
    regen = xp.where(v > 0, xp.fmin(xp.fmax(vertex, lower), 0.0), 0.0)
    motor = xp.where(net_force_N >= 0, net_force_N, regen)
    return motor, motor - net_force_N
