"""Reference optimiser for ADP-Forward: the same N-step problem as a CasADi NLP solved by IPOPT.

Decision variables are the N next speeds; the cost, the force limits, the profile's
comfort limits, the gap constraints (a priced far limit as a cost), and the closed-form
stopping check of every planned state are built from the same equations as the numpy model
(:mod:`ecoacc_codegen.model.expressions` with the CasADi backend), and the
value network from the ONNX weights. IPOPT starts from the bounded optimiser's
answer, so the comparison shows how far the grid search is from the nearest
local optimum. It is a check, not something for the target.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..model import expressions as ex
from ..simulation.comfort import accel_limit_mps2, decel_limits_mps2, has_comfort_limits
from .controller import AdpForwardPolicy
from .onnx_model import ACTIVATIONS

_CASADI_ACTIVATIONS = {
    "Sigmoid": lambda x: 1.0 / (1.0 + ca.exp(-x)),
    "Tanh": ca.tanh,
    "Relu": lambda x: ca.fmax(x, 0.0),
}
assert set(_CASADI_ACTIVATIONS) == set(ACTIVATIONS)

#: A deceleration limit that is off (inf) enters the NLP as this, beyond any car's braking.
BIG_MPS2 = 1e3


class NlpReference:
    """IPOPT on the look-ahead problem of an :class:`AdpForwardPolicy` (same model, same net)."""

    def __init__(self, policy: AdpForwardPolicy) -> None:
        self.policy = policy
        n = policy.steps
        speeds = ca.SX.sym("v_next", n)
        params = ca.SX.sym("p", 2 + n + 1)  # gap, speed, front speeds 0..N
        cost, constraints, lower, upper = self._problem(speeds, params)
        nlp = {"x": speeds, "p": params, "f": cost, "g": ca.vertcat(*constraints)}
        options = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-10,
            "ipopt.acceptable_tol": 1e-8,
            "ipopt.max_iter": 200,
            "ipopt.bound_relax_factor": 0.0,  # speeds exactly within [0, speed_max]
        }
        self.solver = ca.nlpsol("adp_reference", "ipopt", nlp, options)
        self.lower, self.upper = np.array(lower), np.array(upper)

    def _problem(self, speeds: ca.SX, params: ca.SX) -> tuple[ca.SX, list, list, list]:
        pol = self.policy
        veh, fit = pol.models.vehicle, pol.models.controller.fit
        c = pol.config.constraints
        dt, gamma = pol.dt, pol.discount
        weight = pol.config.dp.gap_weight_W_per_m * dt
        accel_max = accel_limit_mps2(c)
        decel_max, decel_low_speed = decel_limits_mps2(c)
        priced = c.gap_max_price_J_per_m > 0.0
        gap, previous = params[0], params[1]
        cost = weight * gap
        constraints, lower, upper = [], [], []
        for k in range(pol.steps):
            v_next = speeds[k]
            v_mean = 0.5 * (previous + v_next)
            force = ex.net_force_for_speed_N(previous, v_next, veh, dt)
            f_max = ex.motor_force_max_N(
                v_mean, fit.force_bar_N, fit.limit_c0_N, fit.limit_c1_W, ex.CASADI
            )
            motor, _ = ex.optimal_split(v_mean, force, fit.power_coeffs, -f_max, ex.CASADI)
            cost += gamma**k * ex.motor_power_W(v_mean, motor, fit.power_coeffs) * dt
            gap = gap + 0.5 * (params[2 + k] + params[3 + k]) * dt - v_mean * dt
            front_next = params[3 + k]
            stopping = (
                gap
                + front_next**2 / (2.0 * pol.config.adp.safety_front_decel_mps2)
                - v_next * dt
                - v_next**2 / (2.0 * pol.config.adp.safety_host_decel_mps2)
            )
            constraints += [
                f_max - force,
                force + f_max + veh.brake_force_max_N,
                gap - c.standstill_gap_m - c.time_gap_s * v_next,
                stopping - c.standstill_gap_m,  # AdpForwardPolicy.can_stop_behind
            ]
            lower += [1e-6, 1e-6, 1e-3, 1e-6]  # strictly inside, as the bounded search checks
            far_m = np.inf if priced else c.gap_max_m - c.standstill_gap_m
            upper += [np.inf, np.inf, far_m, np.inf]
            if has_comfort_limits(c):  # accel - (-decel limit at the speed) >= 0, accel <= max
                accel = (v_next - previous) / dt
                decel = ca.if_else(previous < c.low_speed_mps, decel_low_speed, decel_max)
                constraints += [accel + ca.fmin(decel, BIG_MPS2), accel]
                lower += [0.0, -np.inf]
                upper += [np.inf, accel_max]
            if k < pol.steps - 1:
                cost += gamma ** (k + 1) * weight * gap
            previous = v_next
        inside = ca.fmin(gap, c.gap_max_m)  # the network's axes end at the largest gap
        value, logit = self._network(ca.vertcat(inside, previous, params[2 + pol.steps]))
        value = value + c.gap_max_price_J_per_m * ca.fmax(gap - c.gap_max_m, 0.0)
        constraints.append(logit)
        lower.append(1e-6)  # strictly positive, as the bounded search requires
        upper.append(np.inf)
        return cost + gamma**pol.steps * value, constraints, lower, upper

    def _network(self, state: ca.SX) -> tuple[ca.SX, ca.SX]:
        x = state.T
        for op, layer in self.policy.value_fn.layers:
            x = (
                ca.mtimes(x, ca.DM(layer[0])) + ca.DM(layer[1]).T
                if op == "Gemm"
                else (_CASADI_ACTIVATIONS[op](x))
            )
        return x[0], x[1]

    def solve(
        self, gap_m: float, speed_mps: float, front_mps: np.ndarray, start: np.ndarray
    ) -> tuple[np.ndarray, float, bool]:
        """(speeds, cost, solved) from the starting sequence ``start``."""
        params = np.concatenate([[gap_m, speed_mps], front_mps])
        result = self.solver(
            x0=start, p=params, lbx=0.0, ubx=self.policy.speed_max, lbg=self.lower, ubg=self.upper
        )
        solved = self.solver.stats()["success"]
        speeds = np.clip(np.array(result["x"]).ravel(), 0.0, self.policy.speed_max)
        return speeds, float(result["f"]), bool(solved)


class NlpAdpPolicy(AdpForwardPolicy):
    """ADP-Forward with IPOPT polishing the bounded answer (the reference, not for the target)."""

    name = "adp-nlp"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.reference = NlpReference(self)
        self.objective_gaps: list[float] = []

    def optimise(self, gap_m: float, speed_mps: float, front_mps: np.ndarray) -> np.ndarray:
        bounded = super().optimise(gap_m, speed_mps, front_mps)
        bounded_cost = float(self.sequence_cost(gap_m, speed_mps, front_mps, bounded[None])[0])
        speeds, _, solved = self.reference.solve(gap_m, speed_mps, front_mps, bounded)
        if not solved:
            return bounded
        cost = float(self.sequence_cost(gap_m, speed_mps, front_mps, speeds[None])[0])
        if cost >= bounded_cost:
            return bounded
        self.objective_gaps.append(bounded_cost - cost)
        return speeds
