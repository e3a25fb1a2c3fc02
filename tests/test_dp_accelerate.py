"""The accelerated DP solver ([dp] solver = "accelerated"): the absorbing front speeds solved
exactly, the constant-mode shift, and the table it reaches against the plain solvers."""

from __future__ import annotations

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.config import Config, ConfigError, config_from_mapping
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.dp import table as dp_table
from ecoacc_codegen.dp.accelerate import (
    absorbing_front_speeds,
    constant_mode_shift,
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


def test_constant_mode_shift_applies_only_when_the_states_move_together():
    rng = np.random.default_rng(0)
    value = rng.uniform(1e6, 2e6, 1000)
    free = np.ones(1000, dtype=bool)
    last = np.full(1000, -10.0)
    last[:50] = -3.0  # 5 % of the states (next to the infeasible set) move by less
    previous = last / 0.999
    shifted = value.copy()
    assert constant_mode_shift(shifted, last, previous, free, 0.999)
    np.testing.assert_allclose(shifted - value, -10.0 * 0.999 / 0.001)
    last[:500] = -3.0  # half of them: not a settled constant mode
    untouched = value.copy()
    assert not constant_mode_shift(untouched, last, last / 0.999, free, 0.999)
    np.testing.assert_array_equal(untouched, value)
    assert not constant_mode_shift(untouched, np.zeros(1000), np.zeros(1000), free, 0.999)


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
    assert fast.constant_mode_shifts >= 1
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
