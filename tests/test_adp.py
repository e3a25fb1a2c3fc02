"""ADP: value network training, ONNX artefact, ADP-Forward's bounded optimiser vs IPOPT."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from coarse_config import TINY_ADP

from ecoacc_codegen.adp.artifact import ensure_adp_model, train_adp_model
from ecoacc_codegen.adp.controller import AdpForwardPolicy
from ecoacc_codegen.adp.network import train_value_network
from ecoacc_codegen.adp.nlp import NlpReference
from ecoacc_codegen.adp.onnx_model import INPUT_NAME, OnnxValueFunction, folded_sequential
from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.dp.moves import INFEASIBLE_COST_J, step_cost
from ecoacc_codegen.dp.table import save_value_table, solve_value_table
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate
from ecoacc_codegen.studies.adp_values import TableValueFunction


@pytest.fixture(scope="module")
def config():
    return config_from_mapping(TINY_ADP)


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


@pytest.fixture(scope="module")
def table(config, models):
    return solve_value_table(config, models, ["us06"], progress=False)


@pytest.fixture(scope="module")
def artefact(tmp_path_factory, table, config):
    folder = tmp_path_factory.mktemp("artifacts") / "adp"  # where ensure_adp_model looks
    path, summary = train_adp_model(table, config, folder, progress=False)
    return path, summary


def random_states(table, n=2000, seed=1):
    lows = np.array([a.min for a in table.axes])
    highs = np.array([a.max for a in table.axes])
    return np.random.default_rng(seed).uniform(lows, highs, size=(n, 3))


def test_slope_loss_is_the_mean_squared_error_of_neighbour_differences(table, config):
    """The slope term against a plain loop over grid neighbours (speed, then gap)."""
    from ecoacc_codegen.adp.network import (
        SLOPE_MAX_STEP,
        SLOPE_SCALE,
        PhysicalValueNet,
        _slope_loss,
        table_dataset,
    )

    data, mean, std = table_dataset(table, config.adp.feasible_value_cap * INFEASIBLE_COST_J)
    torch.manual_seed(0)
    net = PhysicalValueNet(config.adp, np.zeros(3), np.full(3, 0.01), mean, std)
    rows = torch.randperm(len(data.target))[:3000]
    with torch.no_grad():
        got = float(_slope_loss(net, data, rows))
        fitted = net.normalised(data.states)[:, 0].numpy()
    target, feasible = data.target.numpy(), data.feasible.numpy() > 0.5
    _, n_speed, n_front = data.shape
    want = 0.0
    for axis, stride in ((1, n_front), (0, n_speed * n_front)):
        errors = []
        for r in rows.numpy():
            if np.unravel_index(r, data.shape)[axis] == data.shape[axis] - 1:
                continue
            step = target[r + stride] - target[r]
            if feasible[r] and feasible[r + stride] and abs(step) < SLOPE_MAX_STEP:
                errors.append(((fitted[r + stride] - fitted[r] - step) / SLOPE_SCALE) ** 2)
        want += float(np.mean(errors))
    assert got == pytest.approx(want, rel=1e-4)


def test_training_is_seeded_and_reports_holdout_errors(table, config):
    net_a, report = train_value_network(table, config.adp, progress=False)
    net_b, _ = train_value_network(table, config.adp, progress=False)
    for a, b in zip(net_a.state_dict().values(), net_b.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert len(report.train_loss) == config.adp.epochs
    assert report.train_loss[-1] < report.train_loss[0]
    assert 0.0 < report.holdout_rrmse < 1.0
    assert report.holdout_points == pytest.approx(0.1 * table.value_J.size, abs=1)


def test_folding_the_normalisation_keeps_the_function(table, config):
    net, _ = train_value_network(table, config.adp, progress=False)
    states = torch.tensor(random_states(table), dtype=torch.float32)
    with torch.no_grad():
        want = net(states).numpy()
        got = folded_sequential(net)(states).numpy()
    scale = np.abs(want[:, 0]).max()  # float32 round-off is relative to the value's scale
    np.testing.assert_allclose(got[:, 0], want[:, 0], rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_allclose(got[:, 1], want[:, 1], atol=1e-4)


def test_onnx_artefact_is_checked_validated_and_described(artefact, table):
    path, summary = artefact
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert {n.op_type for n in model.graph.node} <= {"Gemm", "Sigmoid"}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["table_content_hash"] == table.content_hash
    assert json.loads(meta["input_ranges"])["gap_m"] == [0.0, 2000.0]
    assert "toolkit_version" in meta and "J" in meta["outputs"]
    assert summary["onnx_validation"]["max_rel_error_value"] <= 1e-5
    assert path.with_suffix(".json").is_file()
    assert (path.parent / f"{path.stem}_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_numpy_evaluator_matches_onnxruntime(artefact, table):
    path, _ = artefact
    states = random_states(table).astype(np.float32)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    want = session.run(None, {INPUT_NAME: states})[0]
    value, logit = OnnxValueFunction(path)(states[:, 0], states[:, 1], states[:, 2])
    np.testing.assert_allclose(value, want[:, 0], rtol=1e-5, atol=1e-5 * np.abs(want[:, 0]).max())
    np.testing.assert_allclose(logit, want[:, 1], atol=1e-3)


def test_bad_onnx_files_are_refused(tmp_path, artefact):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    with pytest.raises(EcoAccError, match="not a valid ONNX model"):
        OnnxValueFunction(broken)
    model = onnx.load(str(artefact[0]))
    relu = next(n for n in model.graph.node if n.op_type == "Sigmoid")
    relu.op_type = "Softplus"
    odd = tmp_path / "softplus.onnx"
    onnx.save(model, str(odd))
    with pytest.raises(EcoAccError, match="unsupported operator Softplus"):
        OnnxValueFunction(odd)


def test_bounded_search_has_a_fixed_cost_and_beats_its_coarse_level(artefact, models, config):
    policy = AdpForwardPolicy(OnnxValueFunction(artefact[0]), models, config)
    adp = config.adp
    # each refining level's centre is the level before's best: 3^2 - 1 new sequences
    assert policy.sequences_per_step == adp.search_points**2 + (adp.search_levels - 1) * (3**2 - 1)
    calls = []
    original = policy.sequence_cost

    def counting(*args):
        calls.append(len(args[-1]))
        return original(*args)

    policy.sequence_cost = counting
    front = np.array([20.0, 20.5, 21.0])
    best = policy.optimise(300.0, 18.0, front)
    assert sum(calls) == policy.sequences_per_step
    coarse = dataclasses.replace(config.adp, search_levels=1)
    coarse_policy = AdpForwardPolicy(policy.value_fn, models, config.replace(adp=coarse))
    coarse_best = coarse_policy.optimise(300.0, 18.0, front)
    cost = original(300.0, 18.0, front, np.array([best, coarse_best]))
    assert cost[0] <= cost[1]


@pytest.fixture(scope="module")
def smooth_artefact(tmp_path_factory, table, config):
    """The tiny network fitted to the values only: 30 epochs of the slope term leave a
    surface on which IPOPT stalls at some states (the shipped network is checked by
    ``ecoacc adp check-optimizer``)."""
    values_only = config.replace(adp=dataclasses.replace(config.adp, slope_loss_weight=0.0))
    path, _ = train_adp_model(table, values_only, tmp_path_factory.mktemp("adp0"), False)
    return path


_EXACT_ACTIVATIONS = {
    "Sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)),
    "Tanh": np.tanh,
    "Relu": lambda x: np.maximum(x, 0.0),
}


class _Float64Network:
    """The network in float64 with exact activations: the arithmetic of the CasADi NLP."""

    def __init__(self, value_fn: OnnxValueFunction) -> None:
        self.metadata, self.layers = value_fn.metadata, value_fn.layers

    def __call__(self, gap_m, speed_mps, front_mps):
        x = np.stack(np.broadcast_arrays(gap_m, speed_mps, front_mps), axis=-1).astype(float)
        for op, params in self.layers:
            if op == "Gemm":
                x = x @ params[0].astype(float) + params[1].astype(float)
            else:
                x = _EXACT_ACTIVATIONS[op](x)
        return x[..., 0], x[..., 1]


def test_ipopt_reference_polishes_the_bounded_answer(smooth_artefact, models, config):
    policy = AdpForwardPolicy(OnnxValueFunction(smooth_artefact), models, config)
    reference = NlpReference(policy)
    exact = AdpForwardPolicy(_Float64Network(policy.value_fn), models, config)
    checked = 0
    for gap, speed, front_speed in [
        (300.0, 18.0, 20.0),
        (600.0, 24.0, 22.0),
        (150.0, 10.0, 12.0),
        (900.0, 20.0, 26.0),
    ]:
        front = np.array([front_speed, front_speed + 0.5, front_speed + 1.0])
        bounded = policy.optimise(gap, speed, front)
        bounded_cost = policy.sequence_cost(gap, speed, front, bounded[None])[0]
        if bounded_cost >= INFEASIBLE_COST_J:
            continue  # the tiny test network calls this state infeasible
        speeds, objective, solved = reference.solve(gap, speed, front, bounded)
        assert solved
        assert objective == pytest.approx(
            exact.sequence_cost(gap, speed, front, speeds[None])[0], rel=1e-9, abs=1e-3
        )
        polished = policy.sequence_cost(gap, speed, front, speeds[None])[0]
        assert polished <= bounded_cost + 1.0  # (how close: `ecoacc adp check-optimizer`)
        checked += 1
    assert checked >= 2


def test_ipopt_reference_has_the_road_profiles_limits_and_far_price(smooth_artefact, models):
    """Under the road profile the NLP is the bounded search's problem: the comfort limits
    as constraints, a gap beyond the window priced (its cost the float64 look-ahead's), and
    its answer a feasible sequence no worse than the bounded one."""
    config = Config().replace(constraints=load_config("builtin:road").constraints)
    policy = AdpForwardPolicy(OnnxValueFunction(smooth_artefact), models, config)
    reference = NlpReference(policy)
    exact = AdpForwardPolicy(_Float64Network(policy.value_fn), models, config)
    checked = beyond = 0
    for gap, speed, front_speed in [(140.0, 18.0, 20.0), (170.0, 20.0, 23.0), (60.0, 15.0, 8.0)]:
        front = np.array([front_speed, front_speed + 0.5, front_speed + 1.0])
        bounded = policy.optimise(gap, speed, front)
        bounded_cost = policy.sequence_cost(gap, speed, front, bounded[None])[0]
        if bounded_cost >= INFEASIBLE_COST_J:
            continue
        speeds, objective, solved = reference.solve(gap, speed, front, bounded)
        assert solved
        assert objective == pytest.approx(
            exact.sequence_cost(gap, speed, front, speeds[None])[0], rel=1e-9, abs=1e-3
        )
        assert policy.sequence_cost(gap, speed, front, speeds[None])[0] <= bounded_cost + 1.0
        beyond += gap > config.constraints.gap_max_m
        checked += 1
    assert checked >= 2 and beyond == 1


def test_level0_spans_the_reachable_speeds_within_limits(artefact, models, config):
    """From a standstill level 0 tries only speeds >= 0 (five distinct ones), at the top
    speed only <= max; in between it spans the whole force range."""
    policy = AdpForwardPolicy(OnnxValueFunction(artefact[0]), models, config)
    at_rest = policy.level0_offsets(0.0)
    assert at_rest[0] == 0.0 and at_rest[-1] == pytest.approx(policy.max_up_mps)
    assert len(set(at_rest)) == policy.points
    top = policy.level0_offsets(policy.speed_max)
    assert top[-1] == 0.0 and top[0] == pytest.approx(-policy.max_down_mps)
    cruising = policy.level0_offsets(20.0)
    assert cruising[0] == -policy.max_down_mps and cruising[-1] == policy.max_up_mps
    front = np.full(policy.steps + 1, 5.0)
    assert policy.optimise(300.0, 0.0, front)[0] > 0.0  # sets off behind a moving car


def test_level0_spans_the_comfort_limits_of_the_road_profile(artefact, models):
    """Under the road profile level 0 spans the comfort limits, not the car's force range:
    every one of its speed changes is a feasible move."""
    config = load_config("builtin:road")
    c, dt = config.constraints, config.simulation.time_step_s
    policy = AdpForwardPolicy(OnnxValueFunction(artefact[0]), models, config)
    for speed, decel in ((20.0, c.decel_max_mps2), (3.0, c.decel_max_low_speed_mps2)):
        offsets = policy.level0_offsets(speed)
        assert offsets[0] == pytest.approx(-min(decel * dt, speed))
        assert offsets[-1] == pytest.approx(c.accel_max_mps2 * dt)
        moves = step_cost(models, np.full(offsets.size, speed), speed + offsets, dt, c)
        assert moves.feasible.all()


def test_model_is_found_by_its_table_key(tmp_path, artefact, table, config, models, monkeypatch):
    folder = artefact[0].parent
    assert artefact[0].name.startswith(f"value_net-{table.metadata['inputs_hash'][:12]}-")
    found = ensure_adp_model(config, models, ["us06"], folder.parent, progress=False)
    assert found.path == artefact[0]
    import ecoacc_codegen.adp.artifact as artifact_module

    monkeypatch.setattr(artifact_module, "train_value_network", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):  # other settings: not found, so it would train
        other = config.replace(adp=dataclasses.replace(config.adp, seed=7))
        ensure_adp_model(other, models, ["us06"], folder.parent, progress=False)


def test_the_network_table_is_the_dp_table_on_a_finer_speed_grid(tmp_path, models, monkeypatch):
    """Refinement 2 halves the speed step of the table the network is trained on; the model
    key is that table's inputs hash, found without solving it; a missing model solves it."""
    import ecoacc_codegen.adp.artifact as artifact_module
    from ecoacc_codegen.adp.artifact import adp_table_config, adp_table_key
    from ecoacc_codegen.dp.table import inputs_hash, training_chain

    refined = config_from_mapping(
        {**TINY_ADP, "adp": {**TINY_ADP["adp"], "table_speed_refinement": 2}}
    )
    table_config = adp_table_config(refined)
    assert table_config.dp.speed_step_mps == refined.dp.speed_step_mps / 2
    assert table_config.dp.gap_step_m == refined.dp.gap_step_m
    chain = training_chain(table_config, ["us06"])
    assert len(chain.matrix) == 2 * (len(training_chain(refined, ["us06"]).matrix) - 1) + 1
    key = adp_table_key(refined, models, ["us06"])
    assert key == inputs_hash(table_config, models, chain)
    assert key != adp_table_key(config_from_mapping(TINY_ADP), models, ["us06"])

    trained_on = []

    def stop_before_training(table, *args, **kwargs):
        trained_on.append(table)
        raise InterruptedError

    monkeypatch.setattr(artifact_module, "train_adp_model", stop_before_training)
    with pytest.raises(InterruptedError):
        artifact_module.ensure_adp_model(refined, models, ["us06"], tmp_path, progress=False)
    (table,) = trained_on
    assert table.speed.step == pytest.approx(refined.dp.speed_step_mps / 2)
    assert table.metadata["inputs_hash"] == key


@pytest.mark.slow
def test_adp_cli_and_closed_loop(tmp_path, capsys, table, config, models):
    npz = save_value_table(table, tmp_path / "dp")
    toml = tmp_path / "tiny.toml"
    toml.write_text(
        "[dp]\ngap_step_m = 40.0\nspeed_step_mps = 2.0\ntolerance_J = 50.0\n"
        "discount = 0.99\nevaluation_sweeps = 15\n"
        "[adp]\nepochs = 30\nhidden_units = 24\nbatch_size = 1024\nfeasible_value_cap = 0.4\n"
        "table_speed_refinement = 1\nseeds = 1\n"
    )
    assert (
        main(
            [
                "adp",
                "train",
                "--config",
                str(toml),
                "--table",
                str(npz),
                "--out",
                str(tmp_path / "adp"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "RRMSE" in text and "onnxruntime vs torch" in text
    result = evaluate(
        ["adp"],
        ["us06"],
        ["paper"],
        config.replace(dp=dataclasses.replace(config.dp, train_cycles=("us06",))),
        models,
        progress=False,
        artifacts_dir=tmp_path,
        with_oracle=False,
    )
    row = result.rows[0]
    assert row["policy"] == "adp" and row["collisions"] == 0 and row["gap_violations"] == 0


def test_a_dp_table_stands_in_for_the_network(table, models, config):
    """``ecoacc study adp-values``: the table's own values at its nodes, the network's
    feasibility cap as the logit's sign, and ADP-Forward runs on it."""
    cap_J = config.adp.feasible_value_cap * INFEASIBLE_COST_J
    fn = TableValueFunction(table, {"discount": str(table.discount)}, cap_J)
    idx = [np.array([0, axis.n // 2, axis.n - 1]) for axis in table.axes]
    g, v, f = (axis.points[i] for axis, i in zip(table.axes, idx, strict=True))
    value, logit = fn(g[:, None, None], v[None, :, None], f[None, None, :])
    expected = table.value_J[np.ix_(*idx)]
    np.testing.assert_allclose(value, expected, rtol=1e-12)
    assert np.array_equal(logit > 0.0, expected < cap_J)
    policy = AdpForwardPolicy(fn, models, config)
    best = policy.optimise(300.0, 18.0, np.array([20.0, 20.5, 21.0]))
    assert best.shape == (policy.steps,) and np.all(best >= 0.0)
