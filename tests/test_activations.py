"""The float32 sigmoid the exported networks use (ecoacc_codegen/activations.py)."""

from __future__ import annotations

import numpy as np

from ecoacc_codegen import activations


def exact_sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


def test_sigmoid_is_within_a_few_float_ulps_of_the_exact_one():
    x = np.random.default_rng(3).normal(0.0, 10.0, 200_000).astype(np.float32)
    x = np.concatenate([x, np.linspace(-90, 90, 20_001, dtype=np.float32)])
    got = activations.sigmoid_c(x).astype(np.float64)
    want = exact_sigmoid(x)
    inside = x > -activations.SIGMOID_CLAMP  # below, the clamp holds the value at ~1.6e-38
    assert np.max(np.abs(got - want)[inside] / want[inside]) < 3e-7
    assert np.all(np.abs(got - want)[~inside] < 2e-38)


def test_sigmoid_edges_stay_finite_and_nan_stays_nan():
    x = np.array([np.nan, np.inf, -np.inf, 1e30, -1e30, 87.0, -87.0, 0.0], dtype=np.float32)
    got = activations.sigmoid_c(x)
    assert np.isnan(got[0])
    assert got[1] == 1.0 and got[3] == 1.0 and got[5] == 1.0 and got[7] == 0.5
    assert 0.0 < got[2] < 2e-38 and got[2] == got[4] == got[6]


def test_power_of_two_table_covers_every_reachable_exponent():
    f = np.float32
    t = np.linspace(-activations.SIGMOID_CLAMP, activations.SIGMOID_CLAMP, 100_001, dtype=f)
    k = (t * f(activations.LOG2E) + f(128.5)).astype(np.int32) - 128
    assert k.min() == activations.K_MIN and k.max() == activations.K_MAX
    assert np.ldexp(f(1.0), activations.K_MIN) > 0  # a normal float, no underflow
