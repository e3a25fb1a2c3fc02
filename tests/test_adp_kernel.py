"""ADP-Forward's compiled look-ahead (adp/kernel.py) against its numpy reference, bit for bit.

The shipped value network on the default car: the moves against ``dp.moves.step_cost``,
the network against ``OnnxValueFunction``, whole batches of sequences against
``AdpForwardPolicy.numpy_sequence_cost``, and the controller's commands on the golden
input vectors (tests/golden/adp.json holds the exported C to them).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ecoacc_codegen.adp.artifact import shipped_adp_model
from ecoacc_codegen.adp.controller import AdpForwardPolicy
from ecoacc_codegen.adp.kernel import move_cost, network, pack_model, pack_network
from ecoacc_codegen.adp.onnx_model import OnnxValueFunction
from ecoacc_codegen.config import Config, load_config
from ecoacc_codegen.dp.moves import INFEASIBLE_COST_J, step_cost
from ecoacc_codegen.model import build_models
from ecoacc_codegen.simulation.policy import Observation

GOLDEN = Path(__file__).parent / "golden"


def bits(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.int64)


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


@pytest.fixture(scope="module")
def value_fn(config, models):
    """The paper profile's shipped network."""
    return OnnxValueFunction(shipped_adp_model(config, models))


@pytest.fixture(scope="module")
def policy(value_fn, models, config):
    return AdpForwardPolicy(value_fn, models, config)


@pytest.mark.parametrize("profile", [None, "builtin:road"], ids=["paper", "road"])
def test_moves_are_the_numpy_models_bits(models, config, profile):
    """The same bits and feasibility, the road profile's comfort limits included."""
    if profile is not None:
        config = config.replace(constraints=load_config(profile).constraints)
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.uniform(0.0, 40.0, 4000), np.zeros(200), np.full(200, 40.0)])
    v_next = np.clip(v + rng.uniform(-5.0, 4.0, v.size), -0.5, 40.5)
    v_next[:100] = 0.0  # standing still and stopping
    params = pack_model(models, config)
    want = step_cost(models, v, v_next, config.simulation.time_step_s, config.constraints)
    got = np.array([move_cost(a, b, params) for a, b in zip(v, v_next, strict=True)])
    assert np.array_equal(bits(got[:, 0]), bits(want.cost_J))
    assert np.array_equal(bits(got[:, 1]), bits(want.host_dx_m))
    assert np.array_equal(got[:, 2].astype(bool), want.feasible)
    assert 0 < want.feasible.sum() < v.size  # both kinds of move checked


def test_network_is_the_numpy_evaluators_bits(value_fn):
    rng = np.random.default_rng(4)
    states = rng.uniform([-500.0, -10.0, -10.0], [3000.0, 60.0, 60.0], size=(3000, 3))
    states[:10] *= 1e6  # saturated sigmoids
    net = pack_network(value_fn.layers)
    got = network(states.astype(np.float32), net.layers, net.weights, net.biases, net.width)
    value, logit = value_fn(states[:, 0], states[:, 1], states[:, 2])
    assert np.array_equal(bits(got[:, 0]), bits(value))
    assert np.array_equal(bits(got[:, 1]), bits(logit))


def test_tanh_and_relu_networks_are_the_numpy_evaluators_bits():
    """The other activations [adp] can choose, on a random network (zeros and NaN included)."""
    rng = np.random.default_rng(6)
    layers = []
    for n_in, n_out, activation in ((3, 16, "Tanh"), (16, 16, "Relu"), (16, 2, None)):
        w = rng.normal(size=(n_in, n_out)).astype(np.float32)
        layers.append(("Gemm", (w, rng.normal(size=n_out).astype(np.float32))))
        if activation:
            layers.append((activation, None))
    reference = OnnxValueFunction.__new__(OnnxValueFunction)  # the evaluator, without a file
    reference.layers = layers
    states = rng.normal(scale=3.0, size=(5000, 3))
    states[0] = 0.0
    states[1, 0] = np.nan
    net = pack_network(layers)
    got = network(states.astype(np.float32), net.layers, net.weights, net.biases, net.width)
    value, logit = reference(states[:, 0], states[:, 1], states[:, 2])
    assert np.array_equal(bits(got[:, 0]), bits(value), equal_nan=True)
    assert np.array_equal(bits(got[:, 1]), bits(logit), equal_nan=True)


@pytest.fixture(scope="module")
def road_policy(value_fn, models):
    """The shipped network under the road profile's constraints: a priced far limit."""
    config = Config().replace(constraints=load_config("builtin:road").constraints)
    return AdpForwardPolicy(value_fn, models, config)


@pytest.mark.parametrize("profile", ["paper", "road"])
def test_sequence_costs_are_the_numpy_references_bits(policy, road_policy, profile):
    """The road profile's far limit is priced: sequences that end beyond it are feasible."""
    policy = road_policy if profile == "road" else policy
    far_m = 1.2 * policy.config.constraints.gap_max_m
    rng = np.random.default_rng(5)
    checked = feasible = 0
    for i in range(400):
        speed = rng.uniform(0.0, 40.0)
        gap = rng.uniform(5.0, far_m) if i % 2 else rng.uniform(10.0, 0.2 * far_m)
        front = np.clip(speed + rng.uniform(-4, 4) + rng.uniform(-1.5, 1.5) * np.arange(3), 0, 40)
        sequences = np.clip(speed + np.cumsum(rng.uniform(-3.0, 2.5, (25, 2)), axis=1), 0, 40)
        got = policy.sequence_cost(gap, speed, front, sequences)
        want = policy.numpy_sequence_cost(gap, speed, front, sequences)
        assert np.array_equal(bits(got), bits(want)), (gap, speed, front)
        checked += got.size
        feasible += int(np.sum(got < INFEASIBLE_COST_J))
    assert 0.2 * checked < feasible < checked


def test_a_priced_far_limit_charges_the_end_gap_beyond_it(road_policy, models):
    """Beyond the road profile's largest gap a sequence costs the network's value at the
    largest gap plus the price; with the price at 0 the far limit is hard."""
    c = road_policy.config.constraints
    front = np.full(3, 20.0)
    hold = np.full((1, 2), 20.0)
    start_m = c.gap_max_m + 10.0
    priced = road_policy.sequence_cost(start_m, 20.0, front, hold)[0]
    nearer = road_policy.sequence_cost(start_m - 5.0, 20.0, front, hold)[0]
    assert priced < INFEASIBLE_COST_J
    weight_J = road_policy.config.dp.gap_weight_W_per_m * road_policy.dt * 5.0
    end_J = road_policy.discount**2 * c.gap_max_price_J_per_m * 5.0
    assert priced - nearer == pytest.approx(end_J + (1 + road_policy.discount) * weight_J)
    hard = road_policy.config.replace(constraints=replace(c, gap_max_price_J_per_m=0.0))
    hard_policy = AdpForwardPolicy(road_policy.value_fn, models, hard)
    assert hard_policy.sequence_cost(start_m, 20.0, front, hold)[0] == INFEASIBLE_COST_J


def test_commands_on_the_golden_inputs_are_the_numpy_paths(value_fn, models, config):
    rows = json.loads((GOLDEN / "adp.json").read_text())["inputs"][:120]
    observations = [
        Observation(0.0, *map(float, row[:3]))
        for row in rows
        if row[3] == 1 and np.all(np.isfinite(row[:3]))
    ]
    compiled = AdpForwardPolicy(value_fn, models, config)
    reference = AdpForwardPolicy(value_fn, models, config, compiled=False)
    assert observations
    for obs in observations:
        assert compiled.act(obs) == reference.act(obs)
