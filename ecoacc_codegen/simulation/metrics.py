"""Metrics of one closed-loop run (all from the logged trajectory).

Efficiency is host distance over net battery energy (regeneration counted
negative), in km/kWh; ``energy_kWh`` is the plant's (the motor map's),
``model_energy_kWh`` the controller model's for the same commands, so that a
controller exploiting the model where it is wrong shows. Safety figures are
taken at the sample instants: the minimum time gap over samples with the host
faster than :data:`TIME_GAP_MIN_SPEED_MPS`, the minimum time-to-collision over
samples where the host closes in on the front car.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..config import Config, ConstraintsConfig
from .comfort import (
    accel_limit_mps2,
    braking_jerk_limit_mps3,
    decel_limit_mps2,
    gap_margin_m,
)

J_PER_KWH = 3.6e6
#: Slack on the comfort limits in the metrics (the plant's speeds carry rounding).
COMFORT_TOLERANCE = 1e-6
TIME_GAP_MIN_SPEED_MPS = 1.0
CLOSING_MIN_SPEED_MPS = 0.1


def run_metrics(traj: dict[str, np.ndarray], config: Config, follow: bool) -> dict[str, Any]:
    """The run's figures; gap figures are ``None`` for a run without a front car."""
    dt = config.simulation.time_step_s
    energy = float(np.sum(traj["plant_energy_J"])) / J_PER_KWH
    distance = float(traj["distance_m"][-1])
    accel = np.diff(traj["speed_mps"]) / dt
    jerk = np.diff(accel) / dt
    metrics: dict[str, Any] = {
        "duration_s": float(traj["time_s"][-1] - traj["time_s"][0]),
        "distance_m": distance,
        "energy_kWh": energy,
        "model_energy_kWh": float(np.sum(traj["model_energy_J"])) / J_PER_KWH,
        "km_per_kWh": km_per_kwh(distance, energy),
        "limit_violations": int(np.sum(traj["limited"])),
        "max_abs_accel_mps2": float(np.max(np.abs(accel))) if accel.size else 0.0,
        "rms_jerk_mps3": float(np.sqrt(np.mean(jerk**2))) if jerk.size else 0.0,
        "final_speed_mps": float(traj["speed_mps"][-1]),
        **comfort_metrics(traj, config.constraints, dt),
    }
    metrics.update(_gap_metrics(traj, config) if follow else dict.fromkeys(_GAP_KEYS))
    return metrics


def braking_jerk_mps3(accel_mps2: np.ndarray, dt_s: float) -> np.ndarray:
    """How fast the deceleration grows at each step after the first:
    ``(min(a_k-1, 0) - a_k) / dt`` (positive: braking harder)."""
    return (np.minimum(accel_mps2[:-1], 0.0) - accel_mps2[1:]) / dt_s


def comfort_metrics(
    traj: dict[str, np.ndarray], constraints: ConstraintsConfig, dt_s: float
) -> dict[str, Any]:
    """Largest acceleration, deceleration and braking jerk, and the steps beyond the profile's
    comfort limits that no safety intervention flagged (``flagged`` in the trajectory)."""
    v = traj["speed_mps"]
    accel = np.diff(v) / dt_s
    jerk = braking_jerk_mps3(accel, dt_s)
    jerk_limit = np.array([braking_jerk_limit_mps3(constraints, x) for x in v[1:-1]])
    beyond = (accel > accel_limit_mps2(constraints) + COMFORT_TOLERANCE) | (
        -accel > decel_limit_mps2(constraints, v[:-1]) + COMFORT_TOLERANCE
    )
    beyond[1:] |= jerk > jerk_limit + COMFORT_TOLERANCE
    flagged = np.asarray(traj.get("flagged", np.zeros(accel.size, dtype=bool)), dtype=bool)
    return {
        "max_accel_mps2": float(max(np.max(accel), 0.0)) if accel.size else 0.0,
        "max_decel_mps2": float(max(-np.min(accel), 0.0)) if accel.size else 0.0,
        "max_braking_jerk_mps3": float(max(np.max(jerk), 0.0)) if jerk.size else 0.0,
        "comfort_violations": int(np.sum(beyond & ~flagged[: beyond.size])),
        "safety_interventions": int(np.sum(flagged)),
    }


_GAP_KEYS = (
    "min_gap_m",
    "max_gap_m",
    "final_gap_m",
    "min_time_gap_s",
    "min_ttc_s",
    "collisions",
    "gap_violations",
    "margin_violations",
)


def _gap_metrics(traj: dict[str, np.ndarray], config: Config) -> dict[str, Any]:
    gap, v, vf = traj["gap_m"], traj["speed_mps"], traj["front_speed_mps"]
    moving = v > TIME_GAP_MIN_SPEED_MPS
    closing = v - vf > CLOSING_MIN_SPEED_MPS
    return {
        "min_gap_m": float(np.min(gap)),
        "max_gap_m": float(np.max(gap)),
        "final_gap_m": float(gap[-1]),
        "min_time_gap_s": float(np.min(gap[moving] / v[moving])) if moving.any() else None,
        "min_ttc_s": (float(np.min(gap[closing] / (v - vf)[closing])) if closing.any() else None),
        "collisions": int(np.sum(gap <= 0.0)),
        "gap_violations": int(np.sum(gap > config.constraints.gap_max_m)),
        "margin_violations": margin_violations(gap, v, config.constraints),
    }


def margin_violations(gap_m: np.ndarray, speed_mps: np.ndarray, c: ConstraintsConfig) -> int:
    """Samples inside the profile's smallest gap ``d0 + t_h v`` but not collided (0 < d <=
    d0 + t_h v; none where the profile sets no margin, as the paper's)."""
    inside = (gap_m > 0.0) & (gap_m <= gap_margin_m(c, speed_mps))
    return int(np.sum(inside))


#: A front car this far below its trace at a sample (m/s) did not follow it there.
TRACE_SPEED_TOLERANCE_MPS = 1e-6


def trace_following_metrics(traj: dict[str, np.ndarray], trace_speed_mps: np.ndarray) -> dict:
    """How closely a run drove a speed trace (the front car's own run).

    ``trace_deficit_steps``: samples more than :data:`TRACE_SPEED_TOLERANCE_MPS`
    below the trace; ``trace_max_speed_deficit_mps``: the largest shortfall;
    ``trace_distance_short_m``: the trace's distance minus the distance driven.
    """
    n = min(traj["speed_mps"].size, trace_speed_mps.size)
    deficit = trace_speed_mps[:n] - traj["speed_mps"][:n]
    trace_distance = float(np.sum(0.5 * (trace_speed_mps[1:n] + trace_speed_mps[: n - 1])))
    dt = float(traj["time_s"][1] - traj["time_s"][0]) if n > 1 else 0.0
    return {
        "trace_deficit_steps": int(np.sum(deficit > TRACE_SPEED_TOLERANCE_MPS)),
        "trace_max_speed_deficit_mps": float(max(np.max(deficit), 0.0)),
        "trace_distance_short_m": trace_distance * dt - float(traj["distance_m"][n - 1]),
    }


def km_per_kwh(distance_m: float, energy_kWh: float) -> float | None:
    """Distance per net energy; ``None`` where the net energy is not positive."""
    return distance_m / 1000.0 / energy_kWh if energy_kWh > 0.0 else None


def ratio_vs_front_pct(metrics: dict[str, Any], front: dict[str, Any]) -> float | None:
    """km/kWh as a percentage of the front vehicle's."""
    own, ref = metrics.get("km_per_kWh"), front.get("km_per_kWh")
    return 100.0 * own / ref if own is not None and ref else None


def oracle_gain_share(
    metrics: dict[str, Any], front: dict[str, Any], oracle: dict[str, Any]
) -> float | None:
    """``(c_front - c) / (c_front - c_oracle)`` with ``c`` the consumption in kWh/km."""
    own, ref, best = (m.get("km_per_kWh") for m in (metrics, front, oracle))
    if not (own and ref and best) or best == ref:
        return None
    return (1.0 / ref - 1.0 / own) / (1.0 / ref - 1.0 / best)
