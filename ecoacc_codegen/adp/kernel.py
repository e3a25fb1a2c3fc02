"""ADP-Forward's look-ahead cost of a batch of speed sequences, compiled (numba).

One call per search level replaces the numpy path's many calls on a few dozen sequences
(docs/experiments.md has the speed-up). The arithmetic is the numpy controller's, operation
for operation and in the same order (float64 for the moves, the network in float32 with
each output summed from its bias in input order, the exported C's sigmoid), so the costs
are the same bits: tests/test_adp_kernel.py holds it to the numpy model
(``dp.moves.step_cost``, ``OnnxValueFunction``) and the golden data to it.

The model enters as a float64 parameter vector (:func:`pack_model`, indices ``P_*``) and
the network as flat float32 weights with a layer table (:func:`pack_network`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..activations import EXP_POLY, LN2_HI, LN2_LO, LOG2E, SIGMOID_CLAMP
from ..config import Config
from ..dp.moves import INFEASIBLE_COST_J
from ..model import Models
from ..model.expressions import SPEED_EPS_MPS, static_road_load_N
from ..simulation.comfort import LIMIT_TOLERANCE_MPS2, accel_limit_mps2, decel_limits_mps2

# --- the model's parameters, by index ------------------------------------------------------
P_MASS_KG = 0
P_AERO_HALF_RHO_CDA = 1  # 0.5 rho c_d A as road_load_N multiplies it: ((0.5 rho) c_d) A
P_STATIC_ROAD_LOAD_N = 2
P_BRAKE_MAX_N = 3
P_FORCE_BAR_N = 4
P_LIMIT_C0_N = 5
P_LIMIT_C1_W = 6
P_POWER_C = 7  # 6 coefficients of P_mot, indices 7 .. 12
P_DT_S = 13
P_SPEED_MAX_MPS = 14
P_STANDSTILL_GAP_M = 15
P_TIME_GAP_S = 16
P_GAP_MAX_M = 17
P_SAFETY_FRONT_DECEL = 18
P_SAFETY_HOST_DECEL = 19
P_GAP_WEIGHT_J_PER_M = 20  # gap weight (W/m) times the step
P_ACCEL_MAX_MPS2 = 21  # the comfort limits (inf: none), simulation/comfort.py
P_DECEL_MAX_MPS2 = 22
P_DECEL_MAX_LOW_SPEED_MPS2 = 23
P_LOW_SPEED_MPS = 24
P_GAP_MAX_PRICE_J_PER_M = 25  # the priced far limit (0: beyond gap_max infeasible)
N_PARAMS = 26

# --- the network's layer table: (kind, inputs, outputs, weight offset, bias offset) -------
GEMM, SIGMOID, TANH, RELU = 0, 1, 2, 3
ACTIVATION_KINDS = {"Sigmoid": SIGMOID, "Tanh": TANH, "Relu": RELU}

_F = np.float32
_CLAMP = _F(SIGMOID_CLAMP)
_LOG2E = _F(LOG2E)
_LN2_HI = _F(LN2_HI)
_LN2_LO = _F(LN2_LO)
_POLY = np.array(EXP_POLY, dtype=_F)
_ONE = _F(1.0)
_ROUND = _F(128.5)
_INF = INFEASIBLE_COST_J


@dataclass(frozen=True)
class PackedNetwork:
    """A Gemm/activation chain as flat arrays a compiled function takes."""

    layers: np.ndarray  # (L, 5) int64
    weights: np.ndarray  # float32, each Gemm's (inputs, outputs) matrix row-major
    biases: np.ndarray  # float32
    width: int  # the widest layer


def pack_network(layers: list[tuple[str, object]]) -> PackedNetwork:
    """``OnnxValueFunction.layers`` as a :class:`PackedNetwork`."""
    table, weights, biases, width = [], [], [], 3
    w_at = b_at = 0
    for op, params in layers:
        if op == "Gemm":
            w, b = params
            table.append((GEMM, w.shape[0], w.shape[1], w_at, b_at))
            weights.append(np.ascontiguousarray(w, dtype=_F).ravel())
            biases.append(np.asarray(b, dtype=_F))
            w_at, b_at = w_at + w.size, b_at + b.size
            width = max(width, w.shape[0], w.shape[1])
        else:
            table.append((ACTIVATION_KINDS[op], 0, 0, 0, 0))
    return PackedNetwork(
        np.array(table, dtype=np.int64),
        np.concatenate(weights),
        np.concatenate(biases),
        width,
    )


def pack_model(models: Models, config: Config) -> np.ndarray:
    """The controller model, limits and constraints the look-ahead uses, by ``P_*`` index."""
    veh, fit, c = models.vehicle, models.controller.fit, config.constraints
    p = np.zeros(N_PARAMS)
    p[P_MASS_KG] = veh.mass_kg
    p[P_AERO_HALF_RHO_CDA] = (
        0.5 * veh.air_density_kgpm3 * veh.drag_coefficient * veh.frontal_area_m2
    )
    p[P_STATIC_ROAD_LOAD_N] = static_road_load_N(veh)
    p[P_BRAKE_MAX_N] = veh.brake_force_max_N
    p[P_FORCE_BAR_N] = fit.force_bar_N
    p[P_LIMIT_C0_N] = fit.limit_c0_N
    p[P_LIMIT_C1_W] = fit.limit_c1_W
    p[P_POWER_C : P_POWER_C + 6] = models.controller.coeffs
    p[P_DT_S] = config.simulation.time_step_s
    p[P_SPEED_MAX_MPS] = c.speed_max_mps
    p[P_STANDSTILL_GAP_M] = c.standstill_gap_m
    p[P_TIME_GAP_S] = c.time_gap_s
    p[P_GAP_MAX_M] = c.gap_max_m
    p[P_SAFETY_FRONT_DECEL] = config.adp.safety_front_decel_mps2
    p[P_SAFETY_HOST_DECEL] = config.adp.safety_host_decel_mps2
    p[P_GAP_WEIGHT_J_PER_M] = config.dp.gap_weight_W_per_m * config.simulation.time_step_s
    p[P_ACCEL_MAX_MPS2] = accel_limit_mps2(c)
    p[P_DECEL_MAX_MPS2], p[P_DECEL_MAX_LOW_SPEED_MPS2] = decel_limits_mps2(c)
    p[P_LOW_SPEED_MPS] = c.low_speed_mps
    p[P_GAP_MAX_PRICE_J_PER_M] = c.gap_max_price_J_per_m
    return p


@numba.njit(cache=True)
def _force_max_N(v: float, p: np.ndarray) -> float:
    """``motor_force_max_N``: min(F_bar, c0 + c1 / max(v, eps))."""
    return np.fmin(p[P_FORCE_BAR_N], p[P_LIMIT_C0_N] + p[P_LIMIT_C1_W] / np.fmax(v, SPEED_EPS_MPS))


@numba.njit(cache=True)
def move_cost(v: float, v_next: float, p: np.ndarray) -> tuple[float, float, bool]:
    """``dp.moves.step_cost`` of one move: (energy J or the infeasible cost, host dx m,
    feasible)."""
    dt = p[P_DT_S]
    v_mean = 0.5 * (v + v_next)
    road = p[P_AERO_HALF_RHO_CDA] * (v_mean * v_mean) + p[P_STATIC_ROAD_LOAD_N]
    force = p[P_MASS_KG] * (v_next - v) / dt + road
    if v <= 0.0 and v_next <= 0.0:
        force = 0.0
    force_min = -_force_max_N(v_mean, p)
    low = force_min - p[P_BRAKE_MAX_N]
    accel = (v_next - v) / dt
    decel_max = p[P_DECEL_MAX_LOW_SPEED_MPS2] if v < p[P_LOW_SPEED_MPS] else p[P_DECEL_MAX_MPS2]
    feasible = (
        force <= _force_max_N(v_mean, p) + 1e-9
        and force >= low - 1e-9
        and v_next >= 0.0
        and v_next <= p[P_SPEED_MAX_MPS] + 1e-9
        and accel <= p[P_ACCEL_MAX_MPS2] + LIMIT_TOLERANCE_MPS2
        and -accel <= decel_max + LIMIT_TOLERANCE_MPS2
    )
    c = p[P_POWER_C : P_POWER_C + 6]
    if force >= 0.0:
        motor = force
    elif v_mean > 0.0:
        vertex = -(c[3] + c[5] * (v_mean * v_mean)) / (2.0 * c[4])
        motor = np.fmin(np.fmax(vertex, np.fmax(force, force_min)), 0.0)
    else:
        motor = 0.0
    v3 = v_mean * v_mean * v_mean
    power = (
        c[0] * v_mean
        + c[1] * v3
        + c[2] * v3 * v_mean * v_mean
        + c[3] * v_mean * motor
        + c[4] * v_mean * motor * motor
        + c[5] * v3 * motor
    )
    cost = power * dt if feasible else _INF
    return cost, v_mean * dt, feasible


@numba.njit(cache=True)
def _sigmoid(x: np.float32) -> np.float32:
    """``activations.sigmoid_c`` of one float."""
    y = -x
    if np.isnan(y):
        return y
    t = y if y > -_CLAMP else -_CLAMP
    t = t if t < _CLAMP else _CLAMP
    k = np.int32(t * _LOG2E + _ROUND) - 128
    kf = np.float32(k)
    r = (t - kf * _LN2_HI) - kf * _LN2_LO
    q = _POLY[0]
    for i in range(1, _POLY.size):
        q = q * r + _POLY[i]
    e = (q * (r * r) + r) + _ONE
    two_k = np.float32(np.ldexp(1.0, k))
    return _ONE / (_ONE + e * two_k)


@numba.njit(cache=True)
def network(
    x: np.ndarray, layers: np.ndarray, weights: np.ndarray, biases: np.ndarray, width: int
) -> np.ndarray:
    """``OnnxValueFunction`` on a batch of float32 inputs (M, 3) -> (M, outputs), each
    output summed from its bias in input order."""
    m = x.shape[0]
    a = np.zeros((m, width), dtype=np.float32)
    b = np.zeros((m, width), dtype=np.float32)
    n = x.shape[1]
    a[:, :n] = x
    for row in range(layers.shape[0]):
        kind = layers[row, 0]
        if kind == GEMM:
            n_in, n_out, w0, b0 = layers[row, 1], layers[row, 2], layers[row, 3], layers[row, 4]
            w = weights[w0 : w0 + n_in * n_out].reshape((n_in, n_out))
            bias = biases[b0 : b0 + n_out]
            for s in range(m):
                acc = b[s]
                acc[:n_out] = bias
                for i in range(n_in):
                    xi = a[s, i]
                    w_row = w[i]
                    for j in range(n_out):
                        acc[j] = acc[j] + xi * w_row[j]
            a, b = b, a
            n = n_out
        elif kind == SIGMOID:
            for s in range(m):
                for j in range(n):
                    a[s, j] = _sigmoid(a[s, j])
        elif kind == TANH:
            for s in range(m):
                for j in range(n):
                    a[s, j] = np.float32(np.tanh(np.float64(a[s, j])))
        else:
            for s in range(m):
                for j in range(n):
                    if a[s, j] <= np.float32(0.0):  # numpy.maximum(x, 0): -0 -> 0, NaN stays
                        a[s, j] = np.float32(0.0)
    return a[:, :n].copy()


@numba.njit(cache=True)
def sequence_costs(
    gap_m: float,
    speed_mps: float,
    front_mps: np.ndarray,
    sequences: np.ndarray,
    discount_pow: np.ndarray,
    p: np.ndarray,
    layers: np.ndarray,
    weights: np.ndarray,
    biases: np.ndarray,
    width: int,
) -> np.ndarray:
    """``AdpForwardPolicy.sequence_cost``: each sequence's look-ahead cost (M,) or the
    infeasible cost. discount_pow: gamma^k for k = 0 .. N."""
    m, steps = sequences.shape
    total = np.empty(m)
    feasible = np.ones(m, dtype=np.bool_)
    x = np.empty((m, 3), dtype=np.float32)
    weight = p[P_GAP_WEIGHT_J_PER_M]
    price = p[P_GAP_MAX_PRICE_J_PER_M]
    priced = price > 0.0
    beyond = np.zeros(m)
    for s in range(m):
        total[s] = weight * gap_m
        gap = gap_m
        previous = speed_mps
        for k in range(steps):
            v_next = sequences[s, k]
            cost, dx, move_ok = move_cost(previous, v_next, p)
            gap = gap + 0.5 * (front_mps[k] + front_mps[k + 1]) * p[P_DT_S] - dx
            margin = p[P_STANDSTILL_GAP_M] + p[P_TIME_GAP_S] * v_next
            f = front_mps[k + 1]
            stopping = (
                gap
                + f * f / (2.0 * p[P_SAFETY_FRONT_DECEL])
                - v_next * p[P_DT_S]
                - v_next * v_next / (2.0 * p[P_SAFETY_HOST_DECEL])
            )
            feasible[s] = (
                feasible[s]
                and move_ok
                and not (gap <= margin or (gap > p[P_GAP_MAX_M] and not priced))
                and stopping > p[P_STANDSTILL_GAP_M]
            )
            gap_term = discount_pow[k + 1] * weight * gap if k < steps - 1 else 0.0
            total[s] = total[s] + (discount_pow[k] * cost + gap_term)
            previous = v_next
        beyond[s] = np.fmax(gap - p[P_GAP_MAX_M], 0.0)
        x[s, 0] = np.float32(np.fmin(gap, p[P_GAP_MAX_M]))
        x[s, 1] = np.float32(previous)
        x[s, 2] = np.float32(front_mps[steps])
    y = network(x, layers, weights, biases, width)
    out = np.empty(m)
    for s in range(m):
        value, logit = np.float64(y[s, 0]), np.float64(y[s, 1])
        ok = feasible[s] and logit > 0.0
        end = value + price * beyond[s]
        out[s] = total[s] + discount_pow[steps] * end if ok else _INF
    return out
