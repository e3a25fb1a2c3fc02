"""The front-speed predictors of the look-ahead controllers and ``ecoacc study prediction``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.cli.export_cmd import main as export_main
from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import HASH_NEUTRAL_DEFAULTS, config_from_mapping, hashed_fields
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.front_predictor import (
    fit_predictor,
    front_predictor,
    linear_predictor,
    recent_differences,
)
from ecoacc_codegen.dp.moves import INFEASIBLE_THRESHOLD_J
from ecoacc_codegen.dp.policies import DpForward2Policy
from ecoacc_codegen.errors import ConfigError, EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.simulation.policy import Observation, command_for_speed
from ecoacc_codegen.simulation.simulator import simulate


def _ar_trace(coefficients: list[float], n: int = 20000, seed: int = 3) -> np.ndarray:
    """Speeds whose changes follow ``d_t = sum_j a_j d_(t-1-j) + noise``."""
    rng = np.random.default_rng(seed)
    d = np.zeros(n)
    for t in range(len(coefficients), n):
        past = d[t - len(coefficients) : t][::-1]
        d[t] = float(np.dot(coefficients, past)) + rng.normal(0.0, 0.3)
    return 20.0 + np.cumsum(d)


def test_damped_fit_recovers_the_factor_of_an_ar1_trace():
    phi = 0.6  # d_t = phi d_(t-1) + e: v(t+1)-v(t) = phi d, v(t+2)-v(t) = (phi + phi^2) d
    predictor = fit_predictor("damped", [_ar_trace([phi])], horizon_steps=2)
    assert predictor.coefficients.shape == (2, 1)
    np.testing.assert_allclose(predictor.coefficients[:, 0], [phi, phi + phi**2], atol=0.02)


def test_regression_fit_recovers_an_ar2_trace():
    a1, a2 = 0.5, 0.3
    predictor = fit_predictor("regression", [_ar_trace([a1, a2])], horizon_steps=2)
    # one step: a1, a2, 0, 0; two steps: d(t+1) + d(t+2) = (a1 + a1^2 + a2) d_t + a1 a2 d_(t-1)
    expected = [[a1, a2, 0.0, 0.0], [a1 + a1**2 + a2, a1 * a2 + a2, 0.0, 0.0]]
    np.testing.assert_allclose(predictor.coefficients, expected, atol=0.03)


def test_fit_is_exact_on_a_noise_free_trend():
    v = 5.0 + 0.5 * np.arange(50.0)  # constant acceleration: the linear rule is exact
    np.testing.assert_allclose(fit_predictor("damped", [v], 2).coefficients, [[1.0], [2.0]])


def test_history_pads_with_the_first_sample_and_predictions_are_clipped():
    np.testing.assert_array_equal(recent_differences([3.0], 2), [0.0, 0.0])
    np.testing.assert_array_equal(recent_differences([1.0, 3.0, 4.0], 3), [1.0, 2.0, 0.0])
    linear = linear_predictor(2)
    np.testing.assert_array_equal(linear.predict([10.0, 12.0], 13.0), [12.0, 13.0, 13.0])
    np.testing.assert_array_equal(linear.predict([2.0, 1.0], 40.0), [1.0, 0.0, 0.0])


def test_predictor_key_is_checked_and_hash_neutral():
    assert HASH_NEUTRAL_DEFAULTS[("dp", "front_predictor")] == "linear"
    coarse = config_from_mapping(COARSE)
    assert "front_predictor" not in hashed_fields("dp", coarse.dp)
    with pytest.raises(ConfigError, match="front_predictor"):
        config_from_mapping({"dp": {"front_predictor": "psychic"}})
    damped = config_from_mapping({**COARSE, "dp": {**COARSE["dp"], "front_predictor": "damped"}})
    models = build_models(coarse)
    chain = dp_table.training_chain(coarse, ["hwfet"])
    assert dp_table.inputs_hash(damped, models, chain) == dp_table.inputs_hash(
        coarse, models, chain
    )


def test_fitted_predictor_honours_the_training_set():
    config = config_from_mapping({"dp": {"front_predictor": "regression"}})
    both = front_predictor(config, ("hwfet", "us06"), 2)
    one = front_predictor(config, ("hwfet",), 2)
    assert both.train_cycles == ("hwfet", "us06") and one.train_cycles == ("hwfet",)
    assert not np.array_equal(both.coefficients, one.coefficients)


class _TodaysDp2(DpForward2Policy):
    """DP-II's act as it was written before the predictors (the front speed's trend)."""

    def reset(self) -> None:
        self.previous_front_mps = None

    def act(self, obs):
        d, v, vf = self.measured(obs, self.speed_max)
        previous = vf if self.previous_front_mps is None else self.previous_front_mps
        self.previous_front_mps = vf
        trend = vf - previous
        front = (
            vf,
            float(np.clip(vf + trend, 0.0, self.speed_max)),
            float(np.clip(vf + 2.0 * trend, 0.0, self.speed_max)),
        )
        first = self.candidates(v)
        second = self.candidates(first)
        q = self.pair_costs(d, v, front, first, second)[0]
        best_q = np.min(q, axis=1)
        if not np.min(best_q) < INFEASIBLE_THRESHOLD_J:
            chosen = self.fallback(d, v, vf)
        else:
            best_first = int(np.argmin(best_q))
            chosen = float(first[best_first])
            best_second = float(second[best_first, np.argmin(q[best_first])])
            fine_first = self.refined(chosen)
            fine_second = np.broadcast_to(
                self.refined(best_second), (fine_first.size, self.fine_offsets.size)
            )
            fine_q = self.pair_costs(d, v, front, fine_first, fine_second)[0]
            chosen = float(fine_first[np.argmin(np.min(fine_q, axis=1))])
        return command_for_speed(self.models, v, chosen, self.dt)


def test_default_predictor_gives_todays_dp2_commands(tmp_path):
    config = config_from_mapping({**COARSE, "constraints": {"standstill_gap_m": 2.0}})
    models = build_models(config)
    table = dp_table.ensure_value_table(config, models, ["hwfet"], tmp_path, progress=False)
    new, old = DpForward2Policy(table, models, config), _TodaysDp2(table, models, config)
    cycle = load_cycle("us06").resample(1.0)
    runs = [simulate(p, cycle, models, config, "trip") for p in (new, old)]
    for key in ("motor_force_N", "brake_force_N", "gap_m"):
        np.testing.assert_array_equal(runs[0].trajectory[key], runs[1].trajectory[key])
    # the look-ahead is driven by the front speeds: another predictor drives otherwise
    hold = config.replace(dp=dataclasses.replace(config.dp, front_predictor="hold"))
    other = simulate(DpForward2Policy(table, models, hold), cycle, models, hold, "trip")
    assert not np.array_equal(
        other.trajectory["motor_force_N"], runs[0].trajectory["motor_force_N"]
    )


def test_study_prediction_writes_its_json(tmp_path, write_file, capsys):
    config = write_file(
        "\n".join(
            [
                "[dp]",
                *(f"{k} = {v}" for k, v in COARSE["dp"].items()),
                "[oracle]",
                *(f"{k} = {v}" for k, v in COARSE["oracle"].items()),
            ]
        )
    )
    out = tmp_path / "study"
    args = ["study", "prediction", "--config", str(config), "--out", str(out)]
    kinds = "linear,damped,preview-3,predicted-3,accel-chain,accel-step"
    args += ["--closed-loop", kinds, "--no-oracle"]
    args += ["--cycle", "hwfet"]
    args += ["--artifacts", str(tmp_path / "artifacts"), "--train-cycles", "hwfet,us06"]
    assert main(args) == 0
    study = json.loads((out / "prediction.json").read_text(encoding="utf-8"))
    fits = {(r["fit"], r["predictor"]) for r in study["prediction"]}
    assert ("left out", "regression") in fits and ("in sample", "chain mean") in fits
    linear = [r for r in study["prediction"] if r["predictor"] == "linear"]
    assert all(r["rmse_2_mps"] > r["rmse_1_mps"] > 0 for r in linear)
    policies = {r["policy"] for r in study["closed_loop"]}
    assert policies == {
        "front", "dp1", "dp2 linear", "dp2 damped", "dp preview 3 s", "dp linear 3 s",
        "dp1 accel-chain", "dp2 accel-chain", "dp1 accel-step",
    }  # fmt: skip
    for row in study["closed_loop"]:
        if row["policy"] == "front":  # its own run: no gap
            assert row["mean_gap_m"] is None and row["traction_Wh_per_km"] > 0
        else:
            assert 0.0 <= row["far_edge_share"] <= 1.0 and row["mean_gap_m"] > 0
    assert "RMSE 1 step" in capsys.readouterr().out


def test_preview_names_give_their_horizon():
    from ecoacc_codegen.studies.prediction import check_predictor_names, preview_horizon_s

    assert preview_horizon_s("preview-10") == 10.0 and preview_horizon_s("preview-2.5") == 2.5
    assert preview_horizon_s("preview") is None and preview_horizon_s("preview-0") is None
    assert preview_horizon_s("predicted-5", "predicted-") == 5.0
    check_predictor_names(["linear", "preview", "preview-20", "predicted-5"])
    with pytest.raises(EcoAccError, match="preview-SECONDS"):
        check_predictor_names(["preview-x"])


def test_a_longer_preview_saves_more_and_one_step_is_dp1_with_the_next_speed_known(tmp_path):
    """The V2V preview controller on a coarse road-like window (US06, trip): 1 step of
    preview already beats DP-I's chain, 8 steps save more again; none collides or leaves
    the window."""
    from ecoacc_codegen.dp.preview import DpPreviewPolicy
    from ecoacc_codegen.policies import evaluate
    from ecoacc_codegen.simulation.simulator import front_profile

    road = {
        "gap_max_m": 150.0,
        "gap_max_price_J_per_m": 10000.0,
        "standstill_gap_m": 2.0,
        "time_gap_s": 1.0,
    }
    dp = {**COARSE["dp"], "gap_step_m": 5.0}
    config = config_from_mapping({**COARSE, "dp": dp, "constraints": road})
    models = build_models(config)
    table = dp_table.ensure_value_table(config, models, ["us06"], tmp_path, progress=False)
    cycle = load_cycle("us06")
    profile = front_profile(cycle, config, "trip")
    dp1 = evaluate(["dp1"], [cycle], ["trip"], config, models, False, tmp_path, False).runs[0]
    km_per_kWh = [dp1.metrics["km_per_kWh"]]
    for steps in (1, 8):
        run = simulate(DpPreviewPolicy(table, models, config, profile, steps), cycle, models,
                       config, "trip")  # fmt: skip
        assert run.metrics["collisions"] == 0 and run.metrics["gap_violations"] == 0, steps
        km_per_kWh.append(run.metrics["km_per_kWh"])
    assert km_per_kWh[0] < km_per_kWh[1] < km_per_kWh[2], km_per_kWh


@pytest.mark.parametrize(
    ("key", "value", "policies"),
    [("front_predictor", "damped", "dp1,dp2"), ("front_chain", "speed-accel", "dp1")],
)
def test_export_refuses_a_front_model_the_c_lacks(key, value, policies, tmp_path, write_file,
                                                   capsys):  # fmt: skip
    dp = "".join(f"{k} = {v}\n" for k, v in COARSE["dp"].items())
    config = write_file(f'[dp]\n{dp}{key} = "{value}"\n')
    args = ["--config", str(config), "--artifacts", str(tmp_path / "art")]
    args += ["--out", str(tmp_path / "out"), "--no-closed-loop", "--policy", policies]
    assert export_main(args) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if x.startswith("ecoacc-export")]
    assert len(errors) == 1 and f"{key} = '{value}'" in errors[0], errors
    assert not (tmp_path / "out").exists()


class _FlatValue:
    """A cost-to-go of 0 everywhere, feasible: enough to drive ADP-Forward's search."""

    def __init__(self) -> None:
        self.metadata = {"discount": "0.99"}

    def __call__(self, gap_m, speed_mps, front_mps):
        return np.zeros(np.shape(gap_m)), np.ones(np.shape(gap_m))


@pytest.mark.parametrize("kind", ["linear", "hold", "regression"])
def test_adp_forward_looks_ahead_with_the_configured_predictor(kind, monkeypatch):
    from ecoacc_codegen.adp.controller import AdpForwardPolicy

    config = config_from_mapping({"dp": {"front_predictor": kind}})
    policy = AdpForwardPolicy(_FlatValue(), build_models(config), config, compiled=False)
    seen = []
    monkeypatch.setattr(policy, "optimise", lambda g, v, front: seen.append(front) or [v])
    policy.reset()
    for k, vf in enumerate([10.0, 11.0, 12.5, 13.0, 13.0]):
        policy.act(Observation(float(k), 50.0, 10.0, vf))
    expected = front_predictor(config, config.dp.train_cycles, 2).predict(
        [10.0, 11.0, 12.5, 13.0, 13.0], 40.0
    )
    np.testing.assert_array_equal(seen[-1], expected)
    if kind == "linear":  # today's rule: vf + (vf - previous) * (0, 1, 2)
        np.testing.assert_array_equal(seen[2], 12.5 + 1.5 * np.arange(3))
    if kind == "hold":
        np.testing.assert_array_equal(seen[2], [12.5, 12.5, 12.5])
