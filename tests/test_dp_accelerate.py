"""The accelerated DP solver ([dp] solver = "accelerated"): the absorbing front speeds solved
exactly, the front-speed correction, and the table it reaches against the plain solvers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, ConfigError, config_from_mapping
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.accelerate import (
    SETTLED_VALUE_SHARE,
    TAIL_EVALUATION_SWEEPS,
    _coarse_system,
    absorbing_front_speeds,
    evaluation_block,
    front_speed_correction,
    slice_arguments,
    solve_absorbing_slice,
)
from ecoacc_codegen.dp.engine import CarFollowingGrid, chain_arguments, value_iteration
from ecoacc_codegen.dp.kernels import gap_cell, stationary_sweep
from ecoacc_codegen.dp.markov import fit_front_speed_chain
from ecoacc_codegen.dp.moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J, grid_moves
from ecoacc_codegen.dp.reference import reference_value_iteration
from ecoacc_codegen.model import build_models


def us06_problem(gap_step_m: float, speed_step_mps: float):
    """A coarse grid with the US06 chain: its front speeds above US06's top speed are never
    seen, so the chain keeps them (absorbing)."""
    dp = {**COARSE["dp"], "gap_step_m": gap_step_m, "speed_step_mps": speed_step_mps}
    config = config_from_mapping({**COARSE, "dp": dp})
    gap, speed = dp_table.table_grids(config)
    chain = fit_front_speed_chain([load_cycle("us06")], speed, 1.0)
    moves = grid_moves(build_models(Config()), speed, 1.0, Config().constraints)
    return CarFollowingGrid(gap, speed, moves, config.constraints, 1.0), chain


@pytest.fixture(scope="module")
def problem():
    return us06_problem(40.0, 2.0)


@pytest.fixture(scope="module")
def small_problem():
    return us06_problem(80.0, 4.0)


def test_absorbing_front_speeds_are_the_unseen_ones(problem):
    _, chain = problem
    absorbing = absorbing_front_speeds(chain.matrix)
    assert absorbing and absorbing == [int(f) for f in np.flatnonzero(chain.counts == 0)]


def test_an_absorbing_slice_is_solved_exactly(problem):
    """The slice's values are the fixed point of its own greedy backup (to rounding), which
    plain sweeps reach only after thousands of sweeps at a discount of 0.999."""
    grid, chain = problem
    f = absorbing_front_speeds(chain.matrix)[-1]
    args = {**grid.kernel_arguments(), **chain_arguments(chain, 1.0), "discount": 0.999}
    front_dx_m = float(args["front_dx"][f, 0])
    value, policy, improvements = solve_absorbing_slice(
        args, front_dx_m, (grid.gap.n, grid.speed.n)
    )
    assert 1 < improvements < 100
    one = slice_arguments(args, front_dx_m)
    again, moves = np.empty((*value.shape, 1)), np.empty((*value.shape, 1), dtype=np.int64)
    stationary_sweep(
        value[:, :, None], policy[:, :, None].astype(np.int64), True, **one,
        out_value=again, out_policy=moves,
    )  # fmt: skip
    feasible = value < INFEASIBLE_THRESHOLD_J
    assert feasible.any() and not feasible.all()
    np.testing.assert_array_equal(again[:, :, 0] < INFEASIBLE_THRESHOLD_J, feasible)
    np.testing.assert_allclose(again[:, :, 0][feasible], value[feasible], rtol=1e-9)


@pytest.fixture(scope="module")
def small_tight(small_problem):
    """The small problem solved to 1e-3 J (accelerated), at the default's discount."""
    grid, chain = small_problem
    return value_iteration(grid, chain, 0.999, 1e-3, 5000, 30, progress=False, solver="accelerated")


def test_front_speed_correction_removes_an_error_in_its_basis(small_problem, small_tight):
    """An error ``a_f + b_f u`` (u the gap scaled to [0, 1]) on the settled states of the
    fixed point, one evaluation sweep of its policy, and the correction: what is left is a
    small part of the error (the states next to the feasible set's edge and the gap limit,
    whose transitions leave it, keep some). States off ``free`` are left as they are."""
    grid, chain = small_problem
    gamma = 0.999
    args = {**grid.kernel_arguments(), **chain_arguments(chain, 1.0), "discount": gamma}
    fixed, policy = small_tight.value_J, small_tight.policy.astype(np.int64)
    free = small_tight.feasible.copy()
    free[:, :, small_tight.exact_front_speeds] = False
    settled = free & (fixed < SETTLED_VALUE_SHARE * INFEASIBLE_COST_J)
    rng = np.random.default_rng(1)
    u = (grid.gap.points - grid.gap.points[0]) / (grid.gap.points[-1] - grid.gap.points[0])
    nvf = fixed.shape[2]
    error = rng.uniform(-3e3, 3e3, nvf) + u[:, None, None] * rng.uniform(-3e3, 3e3, nvf)
    start = fixed - np.where(settled, error, 0.0)
    swept, moves = np.empty_like(fixed), np.empty_like(policy)
    stationary_sweep(start, policy, False, **args, out_value=swept, out_policy=moves)
    corrected = swept.copy()
    assert front_speed_correction(corrected, swept - start, free, policy, args)
    before = np.abs(swept - fixed)[settled]
    after = np.abs(corrected - fixed)[settled]
    assert np.median(after) < 0.02 * np.median(before)
    assert np.percentile(after, 95) < 0.05 * np.median(before)
    np.testing.assert_array_equal(corrected[~free], swept[~free])
    assert not front_speed_correction(corrected, swept - start, ~np.ones_like(free), policy, args)


def test_accelerated_solver_reaches_the_same_table_in_fewer_sweeps(small_problem, small_tight):
    """At a discount of 0.999 (the default's), against the 0.2.0 sweeps and a tightly
    converged solution: the same feasible set, and each within the tolerance bound
    tol gamma / (1 - gamma) of the fixed point."""
    grid, chain = small_problem
    gamma, tol = 0.999, 1.0
    plain = value_iteration(grid, chain, gamma, tol, 5000, 30, progress=False)
    fast = value_iteration(grid, chain, gamma, tol, 5000, 30, progress=False, solver="accelerated")
    tight = small_tight
    assert plain.converged and fast.converged and tight.converged
    assert fast.exact_front_speeds == absorbing_front_speeds(chain.matrix)
    assert fast.front_speed_corrections >= 1
    assert fast.sweeps < plain.sweeps / 3
    np.testing.assert_array_equal(fast.feasible, plain.feasible)
    np.testing.assert_array_equal(tight.feasible, plain.feasible)
    bound = tol * gamma / (1 - gamma)
    for solution in (plain, fast):
        assert np.max(np.abs(solution.value_J - tight.value_J)[tight.feasible]) < bound


@pytest.mark.parametrize("far_price", [0.0, 3000.0], ids=["hard-limit", "priced-limit"])
def test_accelerated_solver_reaches_plain_value_iterations_fixed_point(small_problem, far_price):
    """Against the textbook numpy value iteration (a short horizon, so that it is quick), with
    the far limit hard and priced."""
    grid, chain = small_problem
    constraints = dataclasses.replace(grid.constraints, gap_max_price_J_per_m=far_price)
    grid = dataclasses.replace(grid, constraints=constraints)
    fast = value_iteration(grid, chain, 0.9, 0.1, 2000, 15, progress=False, solver="accelerated")
    reference = reference_value_iteration(grid, chain, 0.9, 0.1)
    feasible = reference.value_J < INFEASIBLE_THRESHOLD_J
    np.testing.assert_array_equal(fast.feasible, feasible)
    assert np.max(np.abs(fast.value_J - reference.value_J)[feasible]) < 2 * 0.1 * 0.9 / 0.1


def test_a_priced_far_limit_is_solved_without_the_front_speed_correction(small_problem):
    """At the default's discount, where the hard limit's solve corrects: with a priced far
    limit the solver converges without the correction (whose basis the price breaks) to the
    plain sweeps' table within the tolerance bound."""
    grid, chain = small_problem
    gamma, tol = 0.999, 1.0
    hard = value_iteration(grid, chain, gamma, tol, 5000, 30, progress=False, solver="accelerated")
    assert hard.front_speed_corrections >= 1
    constraints = dataclasses.replace(grid.constraints, gap_max_price_J_per_m=3000.0)
    priced = dataclasses.replace(grid, constraints=constraints)
    fast = value_iteration(
        priced, chain, gamma, tol, 5000, 30, progress=False, solver="accelerated"
    )
    plain = value_iteration(priced, chain, gamma, tol, 5000, 30, progress=False)
    assert fast.converged and plain.converged and fast.front_speed_corrections == 0
    np.testing.assert_array_equal(fast.feasible, plain.feasible)
    bound = 2 * tol * gamma / (1 - gamma)
    assert np.max(np.abs(fast.value_J - plain.value_J)[plain.feasible]) < bound


def test_solver_is_checked():
    with pytest.raises(ConfigError, match="solver"):
        config_from_mapping({"dp": {"solver": "fastest"}})
    with pytest.raises(ValueError, match="unknown DP solver"):
        value_iteration(None, None, 0.9, 1.0, 1, 1, solver="fastest")  # type: ignore[arg-type]


def test_the_coarse_system_sums_the_policys_transitions_state_by_state(small_problem, small_tight):
    """The compiled coarse system (runs of gaps at once) against the same sums taken state
    by state, each next gap interpolated on its own: Gram matrix, moments and operator."""
    grid, chain = small_problem
    a = {**grid.kernel_arguments(), **chain_arguments(chain, 1.0)}
    value, policy = small_tight.value_J, small_tight.policy.astype(np.int64)
    settled = small_tight.feasible & (value < SETTLED_VALUE_SHARE * INFEASIBLE_COST_J)
    settled[:, :, small_tight.exact_front_speeds] = False
    change = np.random.default_rng(3).uniform(-1e3, 1e3, value.shape)
    got = _coarse_system(
        change, settled, policy, a["next_index"], a["next_weight"], a["host_dx"], a["chain_p"],
        a["chain_next"], a["front_dx"], a["gap_points"], a["margin"], float(a["gap_max"]),
        float(a["far_price"]),
    )  # fmt: skip
    for name, g, w in zip(
        ("gram", "moments", "operator"), got, _coarse_sums(a, settled, policy, change), strict=True
    ):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-9, err_msg=name)
    assert got[2].sum() > 0.5 * settled.sum(), "most transitions stay among settled states"


def _coarse_sums(a, settled, policy, change):
    """The coarse system's sums, state by state and transition by transition."""
    gaps = a["gap_points"]
    nd, _, nvf = settled.shape
    u = (gaps - gaps[0]) / (gaps[-1] - gaps[0])
    gram, moments = np.zeros((nvf, 2, 2)), np.zeros((nvf, 2))
    operator = np.zeros((nvf, 2, nvf, 2))
    for i, j, f in zip(*np.nonzero(settled), strict=True):
        basis = np.array([1.0, u[i]])
        gram[f] += np.outer(basis, basis)
        moments[f] += basis * change[i, j, f]
        m = policy[i, j, f]
        for p, lp, front_dx in zip(
            a["chain_p"][f], a["chain_next"][f], a["front_dx"][f], strict=True
        ):
            d_next = gaps[i] + front_dx - a["host_dx"][j, m]
            for jp, w_speed in (
                (a["next_index"][j, m], 1.0 - a["next_weight"][j, m]),
                (a["next_index"][j, m] + 1, a["next_weight"][j, m]),
            ):
                if p == 0.0 or w_speed == 0.0 or not a["margin"][jp] < d_next <= a["gap_max"]:
                    continue
                k, w = gap_cell(d_next, gaps[0], gaps[1] - gaps[0], nd)  # per state
                for node, w_gap in ((k, 1.0 - w), (k + 1, w)):
                    if settled[node, jp, lp]:
                        next_basis = np.array([1.0, u[node]])
                        operator[f, :, lp, :] += p * w_speed * w_gap * np.outer(basis, next_basis)
    return gram, moments, operator


def test_a_sweep_over_some_columns_is_the_full_sweep_there(small_problem, small_tight):
    """``columns_to_sweep``: the chosen (speed, front speed) columns as the full sweep gives
    them, the others' outputs untouched."""
    grid, chain = small_problem
    args = {**grid.kernel_arguments(), **chain_arguments(chain, 1.0), "discount": 0.999}
    value = small_tight.value_J * np.random.default_rng(2).uniform(0.99, 1.01)
    policy = small_tight.policy.astype(np.int64)
    full_value, full_policy = np.empty_like(value), np.empty_like(policy)
    stationary_sweep(value, policy, True, **args, out_value=full_value, out_policy=full_policy)
    columns = np.zeros(value.shape[1:], dtype=bool)
    columns[3, :] = columns[:, 5] = True
    some_value, some_policy = np.full_like(value, -1.0), np.full_like(policy, -1)
    stationary_sweep(
        value, policy, True, **args, out_value=some_value, out_policy=some_policy,
        columns_to_sweep=columns,
    )  # fmt: skip
    np.testing.assert_array_equal(some_value[:, columns], full_value[:, columns])
    np.testing.assert_array_equal(some_policy[:, columns], full_policy[:, columns])
    assert np.all(some_value[:, ~columns] == -1.0) and np.all(some_policy[:, ~columns] == -1)


def test_the_tail_gets_a_short_evaluation_block():
    unchanged = np.zeros((100, 10, 10), dtype=bool)
    assert evaluation_block(20, unchanged) == TAIL_EVALUATION_SWEEPS
    changed = unchanged.copy()
    changed[:50] = True
    assert evaluation_block(20, changed) == 20
    assert evaluation_block(3, unchanged) == min(3, TAIL_EVALUATION_SWEEPS)


def test_an_accelerated_table_is_keyed_on_the_solvers_revision(monkeypatch):
    """A table the accelerated solver (the default) cached before a revision is not reused
    after it; the sweeps solver's tables keep their keys."""
    reference = config_from_mapping({"dp": {"solver": "sweeps"}})
    models = build_models(Config())
    chain = dp_table.training_chain(Config(), ["us06"])
    keys = {c: dp_table.inputs_hash(c, models, chain) for c in (Config(), reference)}
    monkeypatch.setattr(dp_table, "ACCELERATED_REVISION", dp_table.ACCELERATED_REVISION + 1)
    assert dp_table.inputs_hash(Config(), models, chain) != keys[Config()]
    assert dp_table.inputs_hash(reference, models, chain) == keys[reference]


def test_dp_solve_reports_the_accelerated_solvers_work(tmp_path, capsys):
    """`ecoacc dp solve` names the solver, and for the accelerated one what it did."""
    config = tmp_path / "fast.toml"
    config.write_text(
        '[dp]\nsolver = "accelerated"\nevaluation_sweeps = 20\ngap_step_m = 40.0\n'
        "speed_step_mps = 2.0\ntolerance_J = 50.0\n"
    )
    out = tmp_path / "dp"
    argv = ["dp", "solve", "--config", str(config), "--out", str(out), "--train-cycles", "us06"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "solver accelerated" in text and "converged" in text
    (report,) = [line for line in text.splitlines() if "solved exactly" in line]
    assert "front speeds solved exactly (m/s): 38, 40;" in report, report  # above US06
    assert "corrections" in report and "creep sweeps" in report
