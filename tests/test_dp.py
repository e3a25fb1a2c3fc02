"""DP engine (vs brute force), Markov chain, value table artefact, DP-I/II and the oracle."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.cycles import DriveCycle, load_cycle
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.engine import CarFollowingGrid, backward_induction, value_iteration
from ecoacc_codegen.dp.grid import UniformAxis, interp_trilinear
from ecoacc_codegen.dp.kernels import stationary_sweep
from ecoacc_codegen.dp.markov import fit_front_speed_chain
from ecoacc_codegen.dp.moves import INFEASIBLE_COST_J, gap_infeasible, grid_moves, step_cost
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate

#: The paper's constraints (no comfort limits).
PAPER = Config().constraints


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


@pytest.fixture(scope="module")
def coarse():
    return config_from_mapping(COARSE)


def short_cycle() -> DriveCycle:
    t = np.arange(0.0, 121.0)
    v = np.clip(np.minimum(t / 8.0, (120.0 - t) / 8.0), 0.0, 12.0)
    return DriveCycle("short", t, v, "test")


def test_uniform_axis_and_trilinear_interpolation():
    axis = UniformAxis.spanning(0.0, 10.0, 3.0)
    assert axis.n == 5 and axis.max == pytest.approx(10.0) and axis.step == pytest.approx(2.5)
    axes = (UniformAxis(0.0, 1.0, 3), UniformAxis(0.0, 2.0, 3), UniformAxis(-1.0, 1.0, 3))
    x, y, z = np.meshgrid(*(a.points for a in axes), indexing="ij")
    table = 2.0 * x - 3.0 * y + 0.5 * z  # linear: trilinear interpolation is exact
    pts = np.array([[0.3, 1.7, -0.2], [1.9, 3.1, 0.9]])
    got = interp_trilinear(table, axes, pts[:, 0], pts[:, 1], pts[:, 2])
    np.testing.assert_allclose(got, 2.0 * pts[:, 0] - 3.0 * pts[:, 1] + 0.5 * pts[:, 2])
    clamped = interp_trilinear(table, axes, np.array([5.0]), np.array([-1.0]), np.array([0.0]))
    assert clamped[0] == pytest.approx(2.0 * 2.0)  # held at the borders


def test_markov_chain_rows_are_distributions_and_keep_the_drift():
    axis = UniformAxis(0.0, 1.0, 41)
    t = np.arange(0.0, 30.0)
    ramp = DriveCycle("ramp", t, 0.5 * t, "test")  # +0.5 m/s per step
    chain = fit_front_speed_chain([ramp], axis, 1.0)
    np.testing.assert_allclose(chain.matrix.sum(axis=1), 1.0)
    seen = chain.counts > 0
    drift = chain.matrix @ axis.points - axis.points
    np.testing.assert_allclose(drift[seen][1:-1], 0.5, atol=0.2)
    unseen = np.flatnonzero(~seen)
    assert np.all(chain.matrix[unseen, unseen] == 1.0)  # never seen: keeps its speed


def test_step_cost_is_the_controller_model(models):
    v, v_next = np.array([10.0, 20.0]), np.array([11.0, 19.0])
    cost = step_cost(models, v, v_next, 1.0, PAPER)
    v_mean = 0.5 * (v + v_next)
    np.testing.assert_allclose(
        cost.cost_J, models.controller.motor_power_W(v_mean, cost.motor_force_N) * 1.0
    )
    assert cost.feasible.all()
    too_fast = step_cost(models, 30.0, 36.0, 1.0, PAPER)  # 6 m/s^2 at 30 m/s: beyond 75 kW
    assert not too_fast.feasible and too_fast.cost_J == INFEASIBLE_COST_J
    rest = step_cost(models, 0.0, 0.0, 1.0, PAPER)
    assert rest.feasible and rest.cost_J == 0.0


def brute_force_cost(models, constraints, front, gap0, speed_axis, horizon):
    """Cheapest cost over every sequence of next-speed grid indices, simulated exactly."""
    best = np.inf
    for seq in itertools.product(range(speed_axis.n), repeat=horizon):
        d, j, total = gap0, 0, 0.0
        for k, j_next in enumerate(seq):
            move = step_cost(
                models,
                speed_axis.points[j],
                speed_axis.points[j_next],
                1.0,
                dataclasses.replace(constraints, speed_max_mps=speed_axis.max),
            )
            if not move.feasible:
                total = np.inf
                break
            d = d + 0.5 * (front[k] + front[k + 1]) - float(move.host_dx_m)
            if gap_infeasible(constraints, d, speed_axis.points[j_next]):
                total = np.inf
                break
            total += float(move.cost_J)
            j = j_next
        best = min(best, total)
    return best


def test_backward_induction_equals_brute_force(models):
    """Tiny grid where every next state is a grid node: DP must find the enumerated optimum."""
    constraints = dataclasses.replace(Config().constraints, gap_max_m=30.0)
    gap = UniformAxis(0.0, 0.5, 61)  # displacements are multiples of 0.5 m
    speed = UniformAxis(0.0, 1.0, 5)
    front = np.array([1.0, 2.0, 3.0, 2.0, 2.0])
    moves = grid_moves(
        models, speed, 1.0, dataclasses.replace(constraints, speed_max_mps=speed.max)
    )
    grid = CarFollowingGrid(gap, speed, moves, constraints, 1.0)
    solution = backward_induction(grid, front, np.zeros((gap.n, speed.n)), progress=False)
    for gap0 in (1.0, 6.0, 20.0):
        expected = brute_force_cost(models, constraints, front, gap0, speed, front.size - 1)
        i = round(gap0 / gap.step)
        assert solution.value_J[0, i, 0] == pytest.approx(expected, rel=1e-6, abs=1e-3)
    # a state from which every sequence collides is marked infeasible
    assert solution.value_J[0, 0, 4] >= INFEASIBLE_COST_J * 0.99


def test_value_iteration_converges_to_a_fixed_point(models, coarse):
    gap, speed = dp_table.table_grids(coarse)
    chain = fit_front_speed_chain([load_cycle("us06")], speed, 1.0)
    moves = grid_moves(models, speed, 1.0, PAPER)
    grid = CarFollowingGrid(gap, speed, moves, coarse.constraints, 1.0)
    sol = value_iteration(grid, chain, 0.99, 1.0, 2000, 15, progress=False)
    assert sol.converged and sol.residual_J < 1.0
    assert sol.residual_history[-1] < sol.residual_history[0]
    # one more greedy sweep moves the value by no more than the residual (Bellman residual)
    from ecoacc_codegen.dp.engine import chain_arguments

    args = {**grid.kernel_arguments(), **chain_arguments(chain, 1.0), "discount": 0.99}
    again, pol = np.empty_like(sol.value_J), np.empty(sol.value_J.shape, dtype=np.int64)
    stationary_sweep(
        sol.value_J, sol.policy.astype(np.int64), True, **args, out_value=again, out_policy=pol
    )
    feasible = sol.feasible & (again < INFEASIBLE_COST_J / 2)
    assert np.max(np.abs(again - sol.value_J)[feasible]) < 1.0
    # collision states are infeasible, comfortable ones feasible
    assert not sol.feasible[0].any()
    assert sol.feasible[10, 5, 5]


@pytest.mark.parametrize("far_price", [0.0, 3000.0], ids=["hard-limit", "priced-limit"])
def test_compiled_sweep_is_the_textbook_backup(models, coarse, far_price):
    """The numba sweep against the plain-numpy backup (dp/reference.py), from a converged
    table and from a random one: the same moves and the same values to rounding (the sweep
    finds a column's interpolation weight once from its shift, the backup per state); with
    the far limit hard and priced."""
    from ecoacc_codegen.dp.reference import backup, reference_value_iteration, solver_arguments

    gap, speed = dp_table.table_grids(coarse)
    chain = fit_front_speed_chain([load_cycle("us06"), load_cycle("wltc3b")], speed, 1.0)
    moves = grid_moves(models, speed, 1.0, PAPER)
    constraints = dataclasses.replace(coarse.constraints, gap_max_price_J_per_m=far_price)
    grid = CarFollowingGrid(gap, speed, moves, constraints, 1.0)
    args = solver_arguments(grid, chain, 0.99)
    solved = value_iteration(grid, chain, 0.99, 1.0, 2000, 15, progress=False).value_J
    rng = np.random.default_rng(3)
    for value in (solved, rng.uniform(0.0, 2e6, solved.shape)):
        out, pol = np.empty_like(value), np.empty(value.shape, dtype=np.int64)
        stationary_sweep(value, pol, True, **args, out_value=out, out_policy=pol)
        ref_value, ref_policy = backup(value, args)
        np.testing.assert_array_equal(out >= INFEASIBLE_COST_J, ref_value >= INFEASIBLE_COST_J)
        np.testing.assert_allclose(out, ref_value, rtol=1e-11, atol=0.0)
        np.testing.assert_array_equal(pol, ref_policy)
    # the engine's modified policy iteration reaches plain value iteration's fixed point: both
    # within tolerance * gamma / (1 - gamma) of it (a short horizon, so that plain VI is quick)
    solved = value_iteration(grid, chain, 0.9, 1.0, 2000, 15, progress=False).value_J
    reference = reference_value_iteration(grid, chain, 0.9, 1.0)
    feasible = reference.value_J < INFEASIBLE_COST_J / 2
    np.testing.assert_array_equal(feasible, solved < INFEASIBLE_COST_J / 2)
    assert np.max(np.abs(solved - reference.value_J)[feasible]) < 2 * 1.0 * 0.9 / 0.1
    # at the largest gap, with the front car faster: lost for good under the hard limit,
    # the far price plus the way back under the priced one
    edge = solved[-1, 10, 20]
    assert (edge < INFEASIBLE_COST_J / 2) == (far_price > 0.0)


def test_a_priced_far_limit_prices_the_gap_beyond_it():
    """V beyond gap_max is V at gap_max plus the price per metre; inside the margin it stays
    infeasible; with no price beyond is infeasible (the paper's)."""
    from ecoacc_codegen.dp.moves import capped_value_J, far_price_J

    priced = dataclasses.replace(PAPER, gap_max_m=150.0, gap_max_price_J_per_m=1000.0)
    gaps = np.array([100.0, 150.0, 160.0, 0.0])
    values = np.full(4, 5.0e4)
    np.testing.assert_array_equal(far_price_J(priced, gaps), [0.0, 0.0, 1.0e4, 0.0])
    np.testing.assert_array_equal(
        capped_value_J(values, priced, gaps, np.full(4, 10.0)),
        [5.0e4, 5.0e4, 6.0e4, INFEASIBLE_COST_J],
    )
    hard = dataclasses.replace(priced, gap_max_price_J_per_m=0.0)
    assert capped_value_J(values, hard, gaps, np.full(4, 10.0))[2] == INFEASIBLE_COST_J
    assert gap_infeasible(priced, gaps, np.full(4, 10.0))[2]  # the oracle's check stays hard


def test_safety_margin_marks_close_states_infeasible(models):
    config = config_from_mapping(
        {**COARSE, "constraints": {"standstill_gap_m": 2.0, "time_gap_s": 1.0}}
    )
    table = dp_table.solve_value_table(config, models, ["us06"], progress=False)
    gap, speed = table.gap.points, table.speed.points
    too_close = gap[:, None] <= 2.0 + speed[None, :]
    assert not table.feasible[too_close].any()


def test_value_table_round_trip_and_corruption(tmp_path, models, coarse):
    table = dp_table.solve_value_table(coarse, models, ["hwfet"], progress=False)
    path = dp_table.save_value_table(table, tmp_path)
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["transition_model"]["train_cycles"] == ["hwfet"]
    assert meta["convergence"]["converged"] is True
    assert meta["axes"]["gap_m"] == {"min": 0.0, "step": 40.0, "n": 51}
    loaded = dp_table.load_value_table(path)
    np.testing.assert_array_equal(loaded.value_J, table.value_J)
    assert loaded.content_hash == meta["content_hash"]
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["value_J"][3, 3, 3] += 1.0
    np.savez_compressed(path, **arrays)
    with pytest.raises(EcoAccError, match="content hash mismatch"):
        dp_table.load_value_table(path)


def test_ensure_value_table_reuses_by_inputs_hash(tmp_path, models, coarse, monkeypatch):
    first = dp_table.ensure_value_table(coarse, models, ["us06"], tmp_path, progress=False)

    def no_solving(*args, **kwargs):
        raise AssertionError("solved again although an identical table exists")

    monkeypatch.setattr(dp_table, "solve_value_table", no_solving)
    again = dp_table.ensure_value_table(coarse, models, ["us06"], tmp_path, progress=False)
    assert again.content_hash == first.content_hash
    changed = coarse.replace(dp=dataclasses.replace(coarse.dp, discount=0.98))
    with pytest.raises(AssertionError, match="solved again"):
        dp_table.ensure_value_table(changed, models, ["us06"], tmp_path, progress=False)


def test_leave_one_out_drops_the_evaluated_cycle(coarse):
    loo = coarse.replace(dp=dataclasses.replace(coarse.dp, training="leave-one-out"))
    assert dp_table.training_cycles(loo, "us06") == ("hwfet", "wltc3b")
    assert dp_table.training_cycles(coarse, "us06") == ("hwfet", "us06", "wltc3b")
    only = loo.replace(dp=dataclasses.replace(loo.dp, train_cycles=("us06",)))
    with pytest.raises(EcoAccError, match="no training cycle"):
        dp_table.training_cycles(only, "us06")


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["paper", "trip"])
def test_dp_policies_and_oracle_in_closed_loop(tmp_path, models, coarse, protocol):
    result = evaluate(
        ["front", "idm", "dp1", "dp2", "oracle"],
        ["us06"],
        [protocol],
        coarse,
        models,
        progress=False,
        artifacts_dir=tmp_path,
    )
    rows = {r["policy"]: r for r in result.rows}
    for name in ("dp1", "dp2", "oracle"):
        assert rows[name]["collisions"] == 0
        assert rows[name]["gap_violations"] == 0
    oracle = rows["oracle"]["km_per_kWh"]
    assert oracle > rows["front"]["km_per_kWh"] * 1.2
    for name in ("idm", "dp1", "dp2"):  # a deployable controller cannot beat the oracle
        assert rows[name]["km_per_kWh"] < oracle
    assert rows["oracle"]["oracle_gain_share"] == pytest.approx(1.0)
    assert rows["front"]["oracle_gain_share"] == pytest.approx(0.0)
    if protocol == "trip":
        assert rows["oracle"]["trip_completed"] is True


def test_expected_table_is_dp1s_expectation(models, coarse, tmp_path):
    """E(g, v+, v_f) equals the chain's expectation of V' at the grid points, and at an
    off-grid front speed (the row blend is linear, as the interpolation); outside the
    axis it is infeasible; DP-I reads it, one lookup per candidate."""
    from ecoacc_codegen.dp.expected import expected_value_table
    from ecoacc_codegen.dp.moves import capped_value_J
    from ecoacc_codegen.dp.policies import DpForward1Policy

    table = dp_table.ensure_value_table(coarse, models, ["us06"], tmp_path, progress=False)
    expected = expected_value_table(table, coarse)
    dt, front = coarse.simulation.time_step_s, table.chain.axis
    assert expected.gap.step == table.gap.step and expected.gap.min <= -0.5 * front.max * dt
    assert expected.gap.max > coarse.constraints.gap_max_m
    ends = expected.value_J[[0, -1]]
    assert (ends >= INFEASIBLE_COST_J * (1 - 1e-12)).all()  # every transition infeasible there

    def direct(g: float, v_next: float, vf: float) -> float:
        row = table.chain.row(vf)
        gap_next = g + 0.5 * front.points * dt
        raw = interp_trilinear(
            table.value_J, table.axes, gap_next, np.full(front.n, v_next), front.points
        )
        return float(capped_value_J(raw, coarse.constraints, gap_next, v_next) @ row)

    policy = DpForward1Policy(table, models, coarse)
    rng = np.random.default_rng(3)
    for _ in range(40):
        i, j = rng.integers(1, expected.gap.n - 1), rng.integers(0, table.speed.n)
        g, v_next = expected.gap.points[i], table.speed.points[j]
        vf = rng.uniform(0.0, front.max)
        got = float(policy.lookup(np.array([g]), np.array([v_next]), np.array([vf]))[0])
        assert got == pytest.approx(direct(g, v_next, vf), rel=1e-12, abs=1e-6)


def test_dp_forward_sees_only_measurements(models, coarse, tmp_path):
    """DP-II predicts the front from its own history: a changed future changes nothing now."""
    from ecoacc_codegen.dp.policies import DpForward2Policy
    from ecoacc_codegen.simulation.policy import Observation

    table = dp_table.ensure_value_table(coarse, models, ["us06"], tmp_path, progress=False)
    policy = DpForward2Policy(table, models, coarse)
    policy.reset()
    first = policy.act(Observation(0.0, 50.0, 10.0, 12.0))
    second = policy.act(Observation(1.0, 51.0, 10.5, 13.0))
    policy.reset()
    assert policy.act(Observation(0.0, 50.0, 10.0, 12.0)) == first
    assert policy.act(Observation(1.0, 51.0, 10.5, 13.0)) == second


def test_dp_cli_solve_and_evaluate(tmp_path, capsys):
    config = tmp_path / "coarse.toml"
    config.write_text(
        "[dp]\ngap_step_m = 40.0\nspeed_step_mps = 2.0\ntolerance_J = 50.0\ndiscount = 0.99\n"
    )
    out = tmp_path / "dp"
    assert (
        main(
            [
                "dp",
                "solve",
                "--config",
                str(config),
                "--out",
                str(out),
                "--train-cycles",
                "hwfet,us06",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "Bellman residual" in text and "converged" in text
    assert "solver accelerated" in text and "solved exactly" in text
    assert "state-action evaluations per second" in text
    assert len(list(out.glob("value_table-hwfet+us06-*.npz"))) == 1
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(config),
                "--policy",
                "dp1",
                "--cycle",
                "hwfet",
                "--artifacts",
                str(tmp_path),
                "--train-cycles",
                "hwfet,us06",
                "--no-oracle",
                "--json",
            ]
        )
        == 0
    )
    row = json.loads(capsys.readouterr().out)
    assert row["policy"] == "dp1" and row["collisions"] == 0


def test_dp_cli_rejects_unknown_training_cycle(capsys):
    assert main(["dp", "solve", "--train-cycles", "nope"]) == 2
    assert "unknown cycle 'nope'" in capsys.readouterr().err
