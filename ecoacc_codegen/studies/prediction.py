"""How well the look-ahead controllers predict the front car, and where the saving goes.

Two parts (docs/studies/front_speed_prediction.md):

- the error of each front-speed predictor 1 and 2 steps ahead (RMSE and bias, m/s) on
  every training cycle, fitted on all training cycles ("in sample") and without the
  cycle ("left out"): the predictors of ``[dp] front_predictor``
  (:mod:`~ecoacc_codegen.dp.front_predictor`) and the DP table's chain's conditional
  mean ``E[v_f+ | v_f]`` (2 steps: the chain applied twice);
- with ``closed_loop``: the oracle beside DP-I and DP-II (DP-II with each predictor
  asked for, and with ``preview``: the front car's true next two speeds, the bound on
  what any predictor can give DP-II) under one protocol: the share of the oracle's
  saving, the mean gap, the time at either edge of the gap window and the energy per km
  split into traction, regeneration and friction braking; with ``preview-<seconds>``: a
  receding-horizon DP over a V2V preview of that many seconds (what such a link is worth).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import FRONT_PREDICTORS, Config
from ..cycles import DriveCycle, load_cycle
from ..dp.accel_chain import AccelChainDp1, accel_chain_for, one_step_accel_table
from ..dp.front_predictor import (
    FITTED_PREDICTORS,
    FrontSpeedPredictor,
    fit_predictor,
    front_predictor,
    hold_predictor,
    linear_predictor,
    training_pairs,
)
from ..dp.markov import FrontSpeedChain, fit_front_speed_chain
from ..dp.policies import DpForward2Policy
from ..dp.preview import DpPreviewPolicy
from ..dp.table import ValueTable, ensure_value_table, table_grids, training_cycles
from ..errors import EcoAccError
from ..fileio import write_json_atomic, write_text_atomic
from ..model import Models, build_models
from ..policies import evaluate, result_row
from ..simulation.comfort import with_comfort_limits
from ..simulation.policy import Observation
from ..simulation.simulator import SimResult, front_profile, front_speeds, simulate
from ..tables import Column, markdown_table

HORIZON_STEPS = 2
CHAIN = "chain mean"
J_PER_WH = 3600.0

PREDICTION_COLUMNS = (
    Column("cycle", "cycle"),
    Column("fit", "fit"),
    Column("predictor", "predictor"),
    Column("rmse_1_mps", "RMSE 1 step [m/s]", ".3f"),
    Column("bias_1_mps", "bias 1 step [m/s]", "+.3f"),
    Column("rmse_2_mps", "RMSE 2 steps [m/s]", ".3f"),
    Column("bias_2_mps", "bias 2 steps [m/s]", "+.3f"),
)
CLOSED_LOOP_COLUMNS = (
    Column("policy", "policy"),
    Column("cycle", "cycle"),
    Column("ratio_vs_front_pct", "ratio [%]", ".2f"),
    Column("oracle_gain_share", "oracle share", ".2f"),
    Column("mean_gap_m", "mean gap [m]", ".1f"),
    Column("far_edge_share", "at largest gap", ".2f"),
    Column("near_edge_share", "at smallest gap", ".2f"),
    Column("traction_Wh_per_km", "traction [Wh/km]", ".1f"),
    Column("regen_Wh_per_km", "regen [Wh/km]", ".1f"),
    Column("friction_Wh_per_km", "friction brake [Wh/km]", ".1f"),
    Column("rms_accel_mps2", "RMS accel [m/s2]", ".3f"),
)


def cycle_front_speeds(config: Config, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Each cycle's front speeds at the control step."""
    dt = config.simulation.time_step_s
    return {name: load_cycle(name).resample(dt).speed_mps for name in names}


def predictors_for(
    config: Config, speeds: dict[str, np.ndarray], train: Sequence[str]
) -> dict[str, FrontSpeedPredictor]:
    """Every ``front_predictor`` kind for :data:`HORIZON_STEPS`, fitted on ``train``."""
    out = {"linear": linear_predictor(HORIZON_STEPS), "hold": hold_predictor(HORIZON_STEPS)}
    for kind in FITTED_PREDICTORS:
        traces = [speeds[n] for n in train]
        out[kind] = fit_predictor(kind, traces, HORIZON_STEPS, tuple(train))
    return {kind: out[kind] for kind in FRONT_PREDICTORS}


def predictor_paths(predictor: FrontSpeedPredictor, speed_mps: np.ndarray, speed_max_mps: float):
    """(predicted (n, H), actual (n, H)) at every sample with a horizon ahead, the history
    padded with the first sample as the controllers pad it."""
    p = predictor.differences
    padded = np.concatenate([np.full(p, speed_mps[0]), speed_mps])
    features, deltas = training_pairs([padded], p, predictor.horizon_steps)
    now = padded[p : padded.size - predictor.horizon_steps]
    predicted = np.clip(now[:, None] + features @ predictor.coefficients.T, 0.0, speed_max_mps)
    return predicted, now[:, None] + deltas


def chain_paths(chain: FrontSpeedChain, speed_mps: np.ndarray):
    """(the chain's conditional mean 1 and 2 steps ahead (n, 2), actual (n, 2))."""
    points = chain.axis.points
    mean1 = chain.matrix @ points
    mean2 = chain.matrix @ mean1
    now = speed_mps[:-HORIZON_STEPS]
    predicted = np.stack([np.interp(now, points, mean1), np.interp(now, points, mean2)], axis=1)
    actual = np.stack([speed_mps[1:-1], speed_mps[2:]], axis=1)
    return predicted, actual


def error_row(cycle: str, fit: str, predictor: str, predicted: np.ndarray, actual: np.ndarray):
    """RMSE and bias (predicted minus actual) per step ahead."""
    error = predicted - actual
    row: dict[str, Any] = {"cycle": cycle, "fit": fit, "predictor": predictor}
    for h in range(error.shape[1]):
        row[f"rmse_{h + 1}_mps"] = float(np.sqrt(np.mean(error[:, h] ** 2)))
        row[f"bias_{h + 1}_mps"] = float(np.mean(error[:, h]))
    return row


def prediction_errors(config: Config, cycles: Sequence[str] | None = None) -> list[dict]:
    """The error rows of every predictor on every cycle, in sample and left out."""
    train = tuple(config.dp.train_cycles)
    cycles = tuple(cycles or train)
    speeds = cycle_front_speeds(config, sorted(set(train) | set(cycles)))
    _, axis = table_grids(config)
    dt, vmax = config.simulation.time_step_s, config.constraints.speed_max_mps
    rows = []
    for cycle in cycles:
        left_out = tuple(n for n in train if n != cycle)
        fits = [("in sample", train)] + ([("left out", left_out)] if left_out else [])
        for fit, names in fits:
            for kind, predictor in predictors_for(config, speeds, names).items():
                predicted, actual = predictor_paths(predictor, speeds[cycle], vmax)
                rows.append(error_row(cycle, fit, kind, predicted, actual))
            chain = fit_front_speed_chain([load_cycle(n) for n in names], axis, dt)
            rows.append(error_row(cycle, fit, CHAIN, *chain_paths(chain, speeds[cycle])))
    return rows


def coefficient_rows(config: Config) -> list[dict[str, Any]]:
    """The fitted coefficients on all training cycles (rows: steps ahead)."""
    train = tuple(config.dp.train_cycles)
    speeds = cycle_front_speeds(config, train)
    out = []
    for kind, predictor in predictors_for(config, speeds, train).items():
        out.append({"predictor": kind, "coefficients": predictor.coefficients.tolist()})
    return out


def trajectory_figures(run: SimResult, config: Config) -> dict[str, float | None]:
    """Where a run spends its gap and its energy (per km of the host's distance)."""
    traj, c = run.trajectory, config.constraints
    gap, speed = traj["gap_m"][:-1], traj["speed_mps"][:-1]
    edge_m = config.dp.gap_step_m
    smallest_m = c.standstill_gap_m + c.time_gap_s * speed
    km = max(float(traj["distance_m"][-1]) / 1000.0, 1e-9)
    energy = traj["plant_energy_J"] / J_PER_WH
    friction = traj["brake_force_N"] * traj["step_distance_m"] / J_PER_WH
    accel = np.diff(traj["speed_mps"]) / config.simulation.time_step_s
    gap_figures: dict[str, float | None] = {
        "mean_gap_m": float(np.mean(gap)),
        "far_edge_share": float(np.mean(gap >= c.gap_max_m - edge_m)),
        "near_edge_share": float(np.mean(gap <= smallest_m + edge_m)),
    }
    if not np.all(np.isfinite(gap)):  # the front car's own run: no gap
        gap_figures = dict.fromkeys(gap_figures)
    return {
        **gap_figures,
        "traction_Wh_per_km": float(np.sum(np.maximum(energy, 0.0))) / km,
        "regen_Wh_per_km": float(np.sum(np.minimum(energy, 0.0))) / km,
        "friction_Wh_per_km": float(np.sum(friction)) / km,
        "rms_accel_mps2": float(np.sqrt(np.mean(accel**2))) if accel.size else 0.0,
    }


#: ``closed_loop``'s name for DP-II with the front car's true next speeds (not deployable).
PREVIEW = "preview"
#: ``closed_loop``'s names ``preview-<seconds>``: a V2V preview of that many seconds
#: (:class:`~ecoacc_codegen.dp.preview.DpPreviewPolicy`, not deployable without the link).
PREVIEW_HORIZON_PREFIX = "preview-"
#: ``closed_loop``'s names ``predicted-<seconds>``: the same DP over that many seconds of the
#: ``[dp] front_predictor``'s predicted front speeds (no link needed).
PREDICTED_HORIZON_PREFIX = "predicted-"


HORIZON_PREFIXES = (PREVIEW_HORIZON_PREFIX, PREDICTED_HORIZON_PREFIX)
#: ``closed_loop``'s name for DP-I and DP-II over the (front speed, front acceleration)
#: chain's table (:mod:`~ecoacc_codegen.dp.accel_chain`).
ACCEL_CHAIN = "accel-chain"
#: ``closed_loop``'s name for DP-I with that chain's one-step expectation over the
#: first-order table (:func:`~ecoacc_codegen.dp.accel_chain.one_step_accel_table`).
ACCEL_STEP = "accel-step"


def preview_horizon_s(name: str, prefix: str = PREVIEW_HORIZON_PREFIX) -> float | None:
    """The horizon of a ``<prefix><seconds>`` name (None for any other name)."""
    if not name.startswith(prefix):
        return None
    try:
        seconds = float(name[len(prefix) :])
    except ValueError:
        return None
    return seconds if seconds > 0 else None


class PreviewDp2(DpForward2Policy):
    """DP-II that reads the front car's next two speeds from its profile: what a perfect
    predictor would give (a bound on any predictor, not a controller)."""

    def __init__(self, table: ValueTable, models: Models, config: Config, profile: DriveCycle):
        super().__init__(table, models, config)
        self.profile = profile

    def front_path(self, obs: Observation, vf: float) -> tuple[float, float, float]:
        dt = self.dt
        k = round((obs.time_s - float(self.profile.time_s[0])) / dt)
        ahead = [front_speeds(self.profile, k + h)[0] for h in (1, 2)]
        return vf, *(float(np.clip(s, 0.0, self.speed_max)) for s in ahead)


def preview_runs(
    config: Config,
    models: Models,
    cycles: Sequence[str],
    protocol: str,
    artifacts_dir: Path,
    horizon_s: float | None = None,
    predicted: bool = False,
) -> list[SimResult]:
    """DP-II with :class:`PreviewDp2` on each cycle, or (``horizon_s``) the V2V preview
    controller over that horizon (``predicted``: over the front predictor's speeds), held
    to the comfort limits."""
    dt = config.simulation.time_step_s

    def build(table: ValueTable, train: Sequence[str], cycle: DriveCycle):
        profile = front_profile(cycle, config, protocol)
        if horizon_s is None:
            return PreviewDp2(table, models, config, profile)
        steps = max(1, round(horizon_s / dt))
        if predicted:
            predictor = front_predictor(config, train, horizon_steps=steps)
            return DpPreviewPolicy(table, models, config, profile, steps, predictor)
        return DpPreviewPolicy(table, models, config, profile, steps)

    return _table_runs(config, models, cycles, protocol, artifacts_dir, build)


def accel_step_runs(
    config: Config, models: Models, cycles: Sequence[str], protocol: str, artifacts_dir: Path
) -> list[SimResult]:
    """DP-I with the (v_f, a_f) chain's one-step expectation over the first-order table of
    each cycle's training set, held to the comfort limits."""

    def build(table: ValueTable, train: Sequence[str], cycle: DriveCycle):
        one_step = one_step_accel_table(table, accel_chain_for(config, train), config)
        return AccelChainDp1(one_step, models, config)

    return _table_runs(config, models, cycles, protocol, artifacts_dir, build)


def _table_runs(config, models, cycles, protocol, artifacts_dir, build) -> list[SimResult]:
    """On each cycle: the first-order table of its training set (found or solved), the
    study controller ``build(table, train, cycle)`` makes on it, held to the comfort limits,
    and its run."""
    runs = []
    dt = config.simulation.time_step_s
    for name in cycles:
        cycle = load_cycle(name)
        train = training_cycles(config, cycle.name)
        table = ensure_value_table(config, models, train, artifacts_dir / "dp", progress=False)
        policy = build(table, train, cycle)
        limited = with_comfort_limits(policy, models, config.constraints, dt)
        runs.append(simulate(limited, cycle, models, config, protocol))
    return runs


def closed_loop(
    config: Config,
    cycles: Sequence[str],
    protocol: str,
    predictors: Sequence[str],
    artifacts_dir: Path,
    with_oracle: bool = True,
) -> list[dict[str, Any]]:
    """Front, DP-I, DP-II with each predictor and the oracle on each cycle: the figures."""
    models = build_models(config)
    base = ["front", "dp1"] + (["oracle"] if with_oracle else [])
    reference = evaluate(base, cycles, [protocol], config, models, False, artifacts_dir, False)
    runs: dict[tuple[str, str], SimResult] = {(r.policy, r.cycle): r for r in reference.runs}
    for kind in predictors:
        if kind == ACCEL_CHAIN:  # the registry's dp1 and dp2 under [dp] front_chain
            variant = config.replace(dp=dataclasses.replace(config.dp, front_chain="speed-accel"))
            run = evaluate(
                ["dp1", "dp2"], cycles, [protocol], variant, models, False, artifacts_dir, False
            )
            for r in run.runs:
                runs[(f"{r.policy} {ACCEL_CHAIN}", r.cycle)] = r
            continue
        if kind == ACCEL_STEP:
            for r in accel_step_runs(config, models, cycles, protocol, artifacts_dir):
                runs[(f"dp1 {ACCEL_STEP}", r.cycle)] = r
            continue
        if kind == PREVIEW:
            for r in preview_runs(config, models, cycles, protocol, artifacts_dir):
                runs[(f"dp2 {PREVIEW}", r.cycle)] = r
            continue
        horizon_s = preview_horizon_s(kind)
        if horizon_s is not None:
            for r in preview_runs(config, models, cycles, protocol, artifacts_dir, horizon_s):
                runs[(f"dp {PREVIEW} {horizon_s:g} s", r.cycle)] = r
            continue
        horizon_s = preview_horizon_s(kind, PREDICTED_HORIZON_PREFIX)
        if horizon_s is not None:
            label = f"dp {config.dp.front_predictor} {horizon_s:g} s"
            for r in preview_runs(config, models, cycles, protocol, artifacts_dir, horizon_s, True):
                runs[(label, r.cycle)] = r
            continue
        variant = config.replace(dp=dataclasses.replace(config.dp, front_predictor=kind))
        run = evaluate(["dp2"], cycles, [protocol], variant, models, False, artifacts_dir, False)
        for r in run.runs:
            runs[(f"dp2 {kind}", r.cycle)] = r
    rows = []
    for (label, cycle), run in runs.items():
        front, oracle = runs[("front", cycle)], runs.get(("oracle", cycle))
        row = result_row(run, front, oracle)
        row["policy"] = label
        row.update(trajectory_figures(run, config))
        rows.append(row)
    order = {"front": 0, "dp1": 1, "oracle": 9}
    return sorted(rows, key=lambda r: (r["cycle"], order.get(r["policy"], 5), r["policy"]))


def check_predictor_names(names: Sequence[str]) -> None:
    for name in names:
        horizons = (preview_horizon_s(name, p) for p in HORIZON_PREFIXES)
        known = (*FRONT_PREDICTORS, PREVIEW, ACCEL_CHAIN, ACCEL_STEP)
        if name not in known and all(h is None for h in horizons):
            raise EcoAccError(
                f"unknown front predictor '{name}' "
                f"(known: {', '.join(known)}, "
                f"{PREVIEW_HORIZON_PREFIX}SECONDS, {PREDICTED_HORIZON_PREFIX}SECONDS)"
            )


def markdown_report(study: dict[str, Any]) -> str:
    """The study's tables as Markdown."""
    parts = [
        f"Front-speed prediction error ({study['config']}; fitted on "
        f"{', '.join(study['train_cycles'])}):",
        "",
        markdown_table(study["prediction"], PREDICTION_COLUMNS),
    ]
    if study.get("closed_loop"):
        parts += [
            "",
            f"Closed loop ({study['protocol']} protocol, training: {study['training']}):",
            "",
            markdown_table(study["closed_loop"], CLOSED_LOOP_COLUMNS),
        ]
    return "\n".join(parts)


def run_prediction_study(
    config: Config,
    cycles: Sequence[str] | None = None,
    closed_loop_predictors: Sequence[str] = (),
    protocol: str = "trip",
    artifacts_dir: Path = Path("artifacts"),
    with_oracle: bool = True,
) -> dict[str, Any]:
    """Both parts of the study as one JSON-ready dict (the closed loop only if asked for)."""
    check_predictor_names(closed_loop_predictors)
    cycles = list(cycles or config.dp.train_cycles)
    study: dict[str, Any] = {
        "config": config.source,
        "train_cycles": list(config.dp.train_cycles),
        "training": config.dp.training,
        "protocol": protocol,
        "horizon_steps": HORIZON_STEPS,
        "prediction": prediction_errors(config, cycles),
        "coefficients": coefficient_rows(config),
    }
    if closed_loop_predictors:
        study["closed_loop"] = closed_loop(
            config, cycles, protocol, closed_loop_predictors, artifacts_dir, with_oracle
        )
    return study


def write_prediction_study(study: dict[str, Any], out: Path) -> dict[str, Path]:
    """``prediction.json`` and ``prediction.md`` in ``out``."""
    paths = {"json": out / "prediction.json", "markdown": out / "prediction.md"}
    write_json_atomic(paths["json"], study)
    write_text_atomic(paths["markdown"], markdown_report(study) + "\n")
    return paths
