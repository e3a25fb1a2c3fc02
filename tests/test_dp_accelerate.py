"""The accelerated DP solver ([dp] solver = "accelerated"): the absorbing front speeds solved
exactly, the front-speed correction, and the table it reaches against the plain solvers."""

from __future__ import annotations

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.config import Config, ConfigError, config_from_mapping
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.accelerate import (
    absorbing_front_speeds,
    front_speed_correction,
    slice_arguments,
    solve_absorbing_slice,
)
from ecoacc_codegen.dp.engine import CarFollowingGrid, chain_arguments, value_iteration
from ecoacc_codegen.dp.kernels import stationary_sweep
from ecoacc_codegen.dp.markov import fit_front_speed_chain
from ecoacc_codegen.dp.moves import INFEASIBLE_THRESHOLD_J, grid_moves
from ecoacc_codegen.dp.reference import reference_value_iteration
from ecoacc_codegen.model import build_models


def us06_problem(gap_step_m: float, speed_step_mps: float):
    """A coarse grid with the US06 chain: its front speeds above US06's top speed are never
    seen, so the chain keeps them (absorbing)."""
    dp = {**COARSE["dp"], "gap_step_m": gap_step_m, "speed_step_mps": speed_step_mps}
    config = config_from_mapping({**COARSE, "dp": dp})
    gap, speed = dp_table.table_grids(config)
    chain = fit_front_speed_chain([load_cycle("us06")], speed, 1.0)
    moves = grid_moves(build_models(Config()), speed, 1.0, 40.0)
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


def test_front_speed_correction_solves_an_error_of_the_front_speed_alone():
    """Where the value depends on the front speed only, one sweep from zero and the correction
    give the fixed point (I - gamma M)^-1 c; the median ignores states at the feasible set's
    edge, and states off ``free`` are left as they are."""
    rng = np.random.default_rng(0)
    chain = rng.uniform(0.0, 1.0, (6, 6))
    chain /= chain.sum(axis=1, keepdims=True)
    gamma = 0.999
    cost = rng.uniform(1e3, 5e3, 6)
    fixed_point = np.linalg.solve(np.eye(6) - gamma * chain, cost)
    value = np.broadcast_to(cost, (20, 4, 6)).copy()  # one sweep from V = 0
    change = value.copy()
    change[0, :, :] = 1e8  # the edge of the infeasible set: far off each median
    value[0, :, :] = 7.0
    free = np.ones(value.shape, dtype=bool)
    free[0, :, :] = False
    assert front_speed_correction(value, change, free, chain, gamma)
    np.testing.assert_allclose(value[1:], np.broadcast_to(fixed_point, (19, 4, 6)), rtol=1e-12)
    np.testing.assert_array_equal(value[0], 7.0)
    assert not front_speed_correction(value, change, np.zeros_like(free), chain, gamma)


def test_accelerated_solver_reaches_the_same_table_in_fewer_sweeps(small_problem):
    """At a discount of 0.999 (the default's), against the 0.2.0 sweeps and a tightly
    converged solution: the same feasible set, and each within the tolerance bound
    tol gamma / (1 - gamma) of the fixed point."""
    grid, chain = small_problem
    gamma, tol = 0.999, 1.0
    plain = value_iteration(grid, chain, gamma, tol, 5000, 30, progress=False)
    fast, tight = (
        value_iteration(grid, chain, gamma, t, 5000, 30, progress=False, solver="accelerated")
        for t in (tol, 1e-3)
    )
    assert plain.converged and fast.converged and tight.converged
    assert fast.exact_front_speeds == absorbing_front_speeds(chain.matrix)
    assert fast.front_speed_corrections >= 1
    assert fast.sweeps < plain.sweeps / 3
    np.testing.assert_array_equal(fast.feasible, plain.feasible)
    np.testing.assert_array_equal(tight.feasible, plain.feasible)
    bound = tol * gamma / (1 - gamma)
    for solution in (plain, fast):
        assert np.max(np.abs(solution.value_J - tight.value_J)[tight.feasible]) < bound


def test_accelerated_solver_reaches_plain_value_iterations_fixed_point(small_problem):
    """Against the textbook numpy value iteration (a short horizon, so that it is quick)."""
    grid, chain = small_problem
    fast = value_iteration(grid, chain, 0.9, 0.1, 2000, 15, progress=False, solver="accelerated")
    reference = reference_value_iteration(grid, chain, 0.9, 0.1)
    feasible = reference.value_J < INFEASIBLE_THRESHOLD_J
    np.testing.assert_array_equal(fast.feasible, feasible)
    assert np.max(np.abs(fast.value_J - reference.value_J)[feasible]) < 2 * 0.1 * 0.9 / 0.1


def test_solver_is_checked():
    with pytest.raises(ConfigError, match="solver"):
        config_from_mapping({"dp": {"solver": "fastest"}})
    with pytest.raises(ValueError, match="unknown DP solver"):
        value_iteration(None, None, 0.9, 1.0, 1, 1, solver="fastest")  # type: ignore[arg-type]
