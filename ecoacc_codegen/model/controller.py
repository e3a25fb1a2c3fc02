"""Controller model: the paper's regression of motor power and force limits, fitted to the map.

This is the model that DP, ADP and RL optimise and that the exported C
evaluates (the plant model of :mod:`.plant` is what the simulation charges).

RRMSE, as reported here and in the paper, is the root-mean-square error of the
fit divided by the root mean square of the data:
``sqrt(mean((y_fit - y)^2)) / sqrt(mean(y^2))``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from ..config import VehicleConfig
from ..errors import InputDataError
from ..numerics import constrained_lstsq_deterministic, lstsq_deterministic
from . import expressions as ex
from .plant import PlantModel

#: Grid of the fit data: speeds (m/s) x motor forces spanning the plant's limits.
FIT_SPEED_STEP_MPS = 0.5
FIT_FORCE_POINTS = 41
#: Grid on which the fitted losses must be non-negative.
CHECK_SPEED_POINTS = 161
CHECK_FORCE_POINTS = 121


def rrmse(fitted: np.ndarray, data: np.ndarray) -> float:
    """Relative RMSE: RMS of the residual over RMS of the data."""
    fitted, data = np.asarray(fitted, float), np.asarray(data, float)
    return float(np.sqrt(np.mean((fitted - data) ** 2)) / np.sqrt(np.mean(data**2)))


@dataclass(frozen=True)
class ControllerModelFit:
    """Fitted coefficients of P_mot (c1..c6) and of F_m,max/min (F_bar, c0, c1), with RRMSEs."""

    power_coeffs: tuple[float, float, float, float, float, float]
    force_bar_N: float
    limit_c0_N: float
    limit_c1_W: float
    power_rrmse: float
    limit_rrmse: float
    loss_constrained: bool  # the non-negative-loss constraint was active in the fit
    min_loss_W: float  # smallest fitted loss P_mot - F_m v over the operating range
    speed_max_mps: float
    #: where the map's motoring limit reaches 0 (the motor's speed limit), if it does
    motor_top_speed_mps: float | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ControllerModelFit:
        data = dict(data)
        data["power_coeffs"] = tuple(float(c) for c in data["power_coeffs"])
        return cls(**data)


@dataclass(frozen=True)
class ControllerModel:
    """The fitted controller model, evaluable with numpy and as CasADi functions."""

    vehicle: VehicleConfig
    fit: ControllerModelFit

    @property
    def coeffs(self) -> tuple[float, ...]:
        return self.fit.power_coeffs

    def motor_power_W(self, speed_mps: Any, motor_force_N: Any) -> Any:
        return ex.motor_power_W(speed_mps, motor_force_N, self.coeffs)

    def force_max_N(self, speed_mps: Any) -> Any:
        f = self.fit
        return ex.motor_force_max_N(speed_mps, f.force_bar_N, f.limit_c0_N, f.limit_c1_W, ex.NUMPY)

    def force_min_N(self, speed_mps: Any) -> Any:
        f = self.fit
        return ex.motor_force_min_N(speed_mps, f.force_bar_N, f.limit_c0_N, f.limit_c1_W, ex.NUMPY)

    def split(self, speed_mps: Any, net_force_N: Any) -> tuple[Any, Any]:
        """Cheapest (F_m, F_b) for a net force at this speed (see ``optimal_split``)."""
        return ex.optimal_split(
            speed_mps, net_force_N, self.coeffs, self.force_min_N(speed_mps), ex.NUMPY
        )

    @cached_property
    def casadi_functions(self) -> dict[str, ca.Function]:
        """The same equations as CasADi functions (for derivatives and C generation)."""
        v, fm, force = ca.SX.sym("v_mps"), ca.SX.sym("Fm_N"), ca.SX.sym("F_N")
        f = self.fit
        fmin = ex.motor_force_min_N(v, f.force_bar_N, f.limit_c0_N, f.limit_c1_W, ex.CASADI)
        fmax = ex.motor_force_max_N(v, f.force_bar_N, f.limit_c0_N, f.limit_c1_W, ex.CASADI)
        motor, brake = ex.optimal_split(v, force, self.coeffs, fmin, ex.CASADI)
        return {
            "motor_power_W": ca.Function(
                "motor_power_W", [v, fm], [ex.motor_power_W(v, fm, self.coeffs)]
            ),
            "force_max_N": ca.Function("force_max_N", [v], [fmax]),
            "force_min_N": ca.Function("force_min_N", [v], [fmin]),
            "split": ca.Function("split", [v, force], [motor, brake]),
        }


def fit_controller_model(plant: PlantModel, speed_max_mps: float) -> ControllerModelFit:
    """Least-squares fits of P_mot and of the force limits to the plant map.

    Both fits are deterministic to the last bit on every machine
    (:mod:`ecoacc_codegen.numerics`): the coefficients key the DP tables and the
    models trained on them, and the exported C carries them.
    """
    force_bar, c0, c1, limit_err = _fit_force_limits(plant, speed_max_mps)
    v, fm, power = _power_fit_data(plant, speed_max_mps)
    design = _power_design_matrix(v, fm)
    coeffs = lstsq_deterministic(design, power)
    check_v, check_f = _operating_grid(speed_max_mps, force_bar, c0, c1)
    constrained = _min_loss(coeffs, check_v, check_f) < 0.0
    if constrained:
        coeffs = _fit_with_non_negative_loss(plant, design, power, check_v, check_f)
    if coeffs[4] <= 0.0:
        raise InputDataError(f"{plant.motor.source}: fitted P_mot is not convex in F_m (c5 <= 0)")
    return ControllerModelFit(
        power_coeffs=tuple(float(c) for c in coeffs),  # type: ignore[arg-type]
        force_bar_N=force_bar,
        limit_c0_N=c0,
        limit_c1_W=c1,
        power_rrmse=rrmse(ex.motor_power_W(v, fm, coeffs), power),
        limit_rrmse=limit_err,
        loss_constrained=bool(constrained),
        min_loss_W=_min_loss(coeffs, check_v, check_f),
        speed_max_mps=speed_max_mps,
        motor_top_speed_mps=plant.limit_top_speed_mps,
    )


def _power_fit_data(plant: PlantModel, speed_max_mps: float) -> tuple[np.ndarray, ...]:
    """Plant power sampled on speed x force, each force column spanning that speed's limits."""
    speeds = np.arange(FIT_SPEED_STEP_MPS, speed_max_mps + 1e-9, FIT_SPEED_STEP_MPS)
    share = np.linspace(-1.0, 1.0, FIT_FORCE_POINTS)
    v = np.repeat(speeds, share.size)
    s = np.tile(share, speeds.size)
    fm = np.where(s >= 0, s * plant.force_max_N(v), -s * plant.force_min_N(v))
    return v, fm, plant.electric_power_W(v, fm)


def _power_design_matrix(v: np.ndarray, fm: np.ndarray) -> np.ndarray:
    """The regressors of P_mot, as products (``**`` may take a vector library's pow)."""
    v3 = v * v * v
    return np.column_stack([v, v3, v3 * v * v, v * fm, v * fm * fm, v3 * fm])


def _operating_grid(
    speed_max_mps: float, force_bar: float, c0: float, c1: float
) -> tuple[np.ndarray, np.ndarray]:
    """Speed x motor-force points spanning the controller model's own limits."""
    # geometric low end: the paper's form has no standstill term, so low speeds are the risk
    low = np.geomspace(1e-3, speed_max_mps / (CHECK_SPEED_POINTS - 1), 12)[:-1]
    speeds = np.concatenate([low, np.linspace(0.0, speed_max_mps, CHECK_SPEED_POINTS)[1:]])
    share = np.linspace(-1.0, 1.0, CHECK_FORCE_POINTS)
    v = np.repeat(speeds, share.size)
    fm = np.tile(share, speeds.size) * ex.motor_force_max_N(v, force_bar, c0, c1, ex.NUMPY)
    return v, fm


def _min_loss(coeffs: np.ndarray, v: np.ndarray, fm: np.ndarray) -> float:
    """Smallest fitted loss ``P_mot - F_m v`` in W over the given points."""
    return float(np.min(ex.motor_power_W(v, fm, coeffs) - fm * v))


#: A fitted loss this far below zero (W) at a check point counts as non-negative.
LOSS_TOLERANCE_W = 1e-9


def _fit_with_non_negative_loss(
    plant: PlantModel,
    design: np.ndarray,
    power: np.ndarray,
    check_v: np.ndarray,
    check_f: np.ndarray,
) -> np.ndarray:
    """Least squares subject to ``P_mot - F_m v >= 0`` at every check point (an exact QP)."""
    constraints = _power_design_matrix(check_v, check_f)
    coeffs, converged = constrained_lstsq_deterministic(
        design, power, constraints, check_f * check_v, LOSS_TOLERANCE_W
    )
    if not converged:
        raise InputDataError(
            f"{plant.motor.source}: no P_mot fit with non-negative losses over the operating range"
        )
    return coeffs


def _fit_force_limits(plant: PlantModel, speed_max_mps: float) -> tuple[float, float, float, float]:
    """(F_bar, c0, c1, RRMSE) of ``min(F_bar, c0 + c1/v)`` fitted to the plant's limit curve.

    ``F_bar`` is the largest motoring force. The hyperbola is the model above some
    corner speed, ``F_bar`` below it; for every candidate corner (a fit speed), (c0, c1)
    are the least squares of ``c0 + c1/v`` above it against the motoring limit and the
    negated generating limit, and the corner whose model fits all speeds best is kept.
    """
    v = np.linspace(0.0, speed_max_mps, 401)[1:]
    upper, lower = plant.force_max_N(v), plant.force_min_N(v)
    data = np.concatenate([upper, lower])
    force_bar = float(np.max(upper))
    best: tuple[float, float, float] | None = None
    for corner in range(int(np.argmax(upper < force_bar)), v.size - 1):
        speeds = np.concatenate([v[corner:], v[corner:]])
        design = np.column_stack([np.ones_like(speeds), 1.0 / speeds])
        target = np.concatenate([upper[corner:], -lower[corner:]])
        c0, c1 = (float(x) for x in lstsq_deterministic(design, target))
        model = ex.motor_force_max_N(v, force_bar, c0, c1, ex.NUMPY)
        error = rrmse(np.concatenate([model, -model]), data)
        if best is None or error < best[0]:
            best = (error, c0, c1)
    if best is None:
        raise InputDataError(f"{plant.motor.source}: the motoring limit never falls below its peak")
    error, c0, c1 = best
    return force_bar, c0, c1, error
