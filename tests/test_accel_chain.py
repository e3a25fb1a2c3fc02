"""The (front speed, front acceleration) chain and the look-ahead controllers over its table."""

from __future__ import annotations

import json

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.cycles import DriveCycle, load_cycle
from ecoacc_codegen.dp import accel_chain
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.accel_chain import (
    AccelChainDp1,
    AccelChainDp2,
    fit_front_accel_chain,
    solve_accel_chain_table,
)
from ecoacc_codegen.dp.grid import UniformAxis, interp_multilinear, interp_trilinear
from ecoacc_codegen.dp.markov import fit_front_speed_chain
from ecoacc_codegen.errors import ConfigError, EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate
from ecoacc_codegen.simulation.simulator import simulate


def _ramps(repeats: int = 12) -> DriveCycle:
    """Up from 0 to 10 m/s at 1 m/s², then down again at 1 m/s², ``repeats`` times."""
    one = np.concatenate([np.arange(0.0, 10.0), np.arange(10.0, 0.0, -1.0)])
    speed = np.concatenate([np.tile(one, repeats), [0.0]])
    return DriveCycle("ramps", np.arange(speed.size, dtype=float), speed, "test")


def _mean_next_speed(matrix_row: np.ndarray, speeds: np.ndarray) -> float:
    return float(matrix_row @ speeds)


def test_the_chain_keeps_the_front_cars_trend_where_the_first_order_chain_loses_it():
    """On ramps up and down through 5 m/s, the first-order chain's mean next speed from
    5 m/s is 5 m/s (up as often as down); from (5 m/s, +1 m/s²) the chain says 6 m/s,
    from (5 m/s, -1 m/s²) 4 m/s."""
    speed_axis = UniformAxis(0.0, 1.0, 12)
    cycle = _ramps()
    first = fit_front_speed_chain([cycle], speed_axis, 1.0)
    assert abs(_mean_next_speed(first.matrix[5], speed_axis.points) - 5.0) < 0.05
    chain = fit_front_accel_chain([cycle], speed_axis, 1.0, UniformAxis(-2.0, 1.0, 5))
    np.testing.assert_allclose(chain.matrix.sum(axis=1), 1.0)
    speeds = chain.axis.points
    up, down = chain.axis.index(5, 3), chain.axis.index(5, 1)  # a_f = +1 and -1 m/s²
    assert _mean_next_speed(chain.matrix[up], speeds) > 5.9
    assert _mean_next_speed(chain.matrix[down], speeds) < 4.1
    # a state never seen moves as the first-order chain says, at the implied acceleration
    never = chain.axis.index(5, 4)  # +2 m/s²
    assert chain.counts[never] == 0
    np.testing.assert_allclose(
        _mean_next_speed(chain.matrix[never], speeds),
        _mean_next_speed(first.matrix[5], speed_axis.points),
    )


def test_multilinear_interpolation_is_the_trilinear_one_in_three_dimensions():
    rng = np.random.default_rng(3)
    table = rng.normal(size=(4, 5, 6))
    axes = (UniformAxis(0.0, 2.0, 4), UniformAxis(-1.0, 0.5, 5), UniformAxis(0.0, 1.0, 6))
    pts = [rng.uniform(-1.0, 7.0, 50) for _ in range(3)]
    np.testing.assert_array_equal(
        interp_multilinear(table, axes, pts), interp_trilinear(table, axes, *pts)
    )
    four = rng.normal(size=(3, 3, 3, 3))
    unit = UniformAxis(0.0, 1.0, 3)
    # linear in every axis: exact at any point inside
    lin = np.add.outer(np.add.outer(np.arange(3.0), 2 * np.arange(3.0)), np.arange(3.0))
    lin = np.add.outer(lin, -np.arange(3.0))
    x = [np.array([0.3]), np.array([1.7]), np.array([0.5]), np.array([1.25])]
    got = interp_multilinear(lin, (unit,) * 4, x)
    np.testing.assert_allclose(got, 0.3 + 2 * 1.7 + 0.5 - 1.25)
    assert interp_multilinear(four, (unit,) * 4, [np.array([0.0])] * 4) == four[0, 0, 0, 0]


def test_the_tables_controllers_drive_a_coarse_road_window(tmp_path):
    """Solved on a coarse road-like window from the first-order table, DP-I and DP-II over
    the (v_f, a_f) table finish US06 (trip) inside the window without a collision."""
    road = {"gap_max_m": 150.0, "gap_max_price_J_per_m": 10000.0, "time_gap_s": 1.0}
    config = config_from_mapping({**COARSE, "dp": {**COARSE["dp"], "gap_step_m": 10.0},
                                  "constraints": road})  # fmt: skip
    models = build_models(config)
    train = ("us06",)
    start = dp_table.ensure_value_table(config, models, train, tmp_path, progress=False)
    table = solve_accel_chain_table(config, models, train, progress=False, start=start)
    assert table.metadata["convergence"]["converged"]
    assert table.value_J.shape == (*start.value_J.shape, table.chain.axis.accel.n)
    cycle = load_cycle("us06")
    for policy in (AccelChainDp1(table, models, config),
                   AccelChainDp2(table, models, config, train)):  # fmt: skip
        run = simulate(policy, cycle, models, config, "trip")
        assert run.metrics["collisions"] == 0, policy.name
        assert run.metrics["gap_violations"] == 0, policy.name
        assert run.metrics["km_per_kWh"] > 0


_ROAD = {"gap_max_m": 150.0, "gap_max_price_J_per_m": 10000.0, "time_gap_s": 1.0}


def test_front_chain_key_picks_the_table_of_dp1_and_dp2_and_reuses_it(tmp_path, monkeypatch):
    """``[dp] front_chain = "speed-accel"``: evaluate's DP-I and DP-II look ahead on the
    (v_f, a_f) table, solved once into the artefacts and loaded the next time; the
    first-order table keeps its key."""
    dp = {**COARSE["dp"], "gap_step_m": 10.0}
    plain = config_from_mapping({**COARSE, "dp": dp, "constraints": _ROAD})
    config = config_from_mapping({**COARSE, "dp": {**dp, "front_chain": "speed-accel"},
                                  "constraints": _ROAD})  # fmt: skip
    models = build_models(config)
    chain = dp_table.training_chain(config, ("hwfet",))
    assert dp_table.inputs_hash(config, models, chain) == dp_table.inputs_hash(plain, models, chain)
    cycle = load_cycle("hwfet")
    first = evaluate(["dp1", "dp2"], [cycle], ["trip"], config, models, False, tmp_path, False)
    assert len(list((tmp_path / "dp").glob("accel_chain_table-*.npz"))) == 1
    assert [r.policy for r in first.runs] == ["dp1", "dp2"]  # the rows keep their names
    before = evaluate(["dp1", "dp2"], [cycle], ["trip"], plain, models, False, tmp_path, False)

    def no_solve(*args, **kwargs):
        raise AssertionError("the saved (v_f, a_f) table is not solved again")

    monkeypatch.setattr(accel_chain, "solve_accel_chain_table", no_solve)
    again = evaluate(["dp1", "dp2"], [cycle], ["trip"], config, models, False, tmp_path, False)
    for a, b, c in zip(first.runs, again.runs, before.runs, strict=True):
        assert a.metrics["km_per_kWh"] == b.metrics["km_per_kWh"]
        assert a.metrics["km_per_kWh"] != c.metrics["km_per_kWh"]  # another table drives
    saved = next((tmp_path / "dp").glob("accel_chain_table-*.npz"))
    metadata = json.loads(saved.with_suffix(".json").read_text(encoding="utf-8"))
    metadata["content_hash"] = "0" * 64
    saved.with_suffix(".json").write_text(json.dumps(metadata), encoding="utf-8")
    with pytest.raises(EcoAccError, match="content hash"):
        accel_chain.load_accel_chain_table(saved)


def test_an_unknown_front_chain_is_refused():
    with pytest.raises(ConfigError, match="front_chain"):
        config_from_mapping({"dp": {"front_chain": "speed+jerk"}})


def test_the_one_step_table_under_the_lifted_first_order_chain_is_dp1s_own_table(tmp_path):
    """Over the first-order table, the one-step expectation under the first-order chain lifted
    to (v_f, a_f) states is DP-I's first-order expectation at every acceleration; under the
    fitted chain it is not (the acceleration changes the expectation)."""
    from ecoacc_codegen.dp.expected import expected_value_table

    config = config_from_mapping(COARSE)
    models = build_models(config)
    train = ("us06",)
    first = dp_table.ensure_value_table(config, models, train, tmp_path, progress=False)
    fitted = accel_chain.accel_chain_for(config, train)
    lifted = accel_chain.FrontAccelChain(
        fitted.axis,
        accel_chain.first_order_rows(first.chain, fitted.axis, config.simulation.time_step_s),
        fitted.counts,
        fitted.cycles,
    )
    one_step = accel_chain.one_step_accel_table(first, lifted, config)
    reference = expected_value_table(first, config)
    assert one_step.expected_gap == reference.gap
    for m in range(fitted.axis.accel.n):
        np.testing.assert_allclose(one_step.expected_J[..., m], reference.value_J, rtol=1e-12)
    with_trend = accel_chain.one_step_accel_table(first, fitted, config)
    assert not np.allclose(with_trend.expected_J[..., 0], with_trend.expected_J[..., -1])
