"""A front-car model with a trend: a Markov chain over (front speed, front acceleration).

The value table's chain P(v_f+ | v_f) is first order in the front speed, so its conditional
mean carries no trend: a car that has been braking for three seconds is as likely to speed
up as one cruising. This chain's state is the pair (v_f, a_f), ``a_f`` the front speed's last
change over the step, on a speed axis (the table's) and an acceleration axis; a transition
goes to (v_f+, a_f+) with ``a_f+ = (v_f+ - v_f) / dt``. Estimated from drive cycles as the
first-order chain is: each observed transition is spread over the surrounding grid states
with linear weights, now and next (four and four). A state's row blends what was seen there
with the first-order chain's row (:data:`PRIOR_TRANSITIONS` transitions' weight), so a
state seen rarely or never still moves as the first-order chain says.

The solver sees the pairs as one front axis of ``n_speed * n_accel`` states (speed-major,
:class:`FrontStateAxis`): the value table becomes V(d, v, s), four-dimensional in
(d, v, v_f, a_f). :class:`AccelChainTable` holds it with the lookups the look-ahead
controllers need, and :class:`AccelChainDp1` and :class:`AccelChainDp2` look ahead on it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..config import Config
from ..cycles import DriveCycle, load_cycle
from ..errors import EcoAccError
from ..model import Models
from ..simulation.policy import Action, Observation
from .engine import StationarySolution
from .expected import extended_gap_axis
from .front_predictor import front_predictor
from .grid import UniformAxis, interp_multilinear
from .markov import FrontSpeedChain, fit_front_speed_chain
from .moves import capped_value_J
from .policies import DpForward1Policy, DpForward2Policy, _TableLookAhead
from .table import (
    ValueTable,
    ensure_value_table,
    inputs_hash,
    read_table_files,
    solve_stationary,
    table_grid,
    table_grids,
    training_chain,
    write_table_files,
)

#: How much the first-order chain's row weighs in a state's row, in observed transitions.
PRIOR_TRANSITIONS = 1.0
#: The saved table's layout (:func:`save_accel_chain_table`).
FORMAT_VERSION = 1
#: The chain's acceleration axis: -2 .. 2 m/s² in steps of 0.5 m/s² (9 nodes).
ACCEL_AXIS = UniformAxis(-2.0, 0.5, 9)


@dataclass(frozen=True)
class FrontStateAxis:
    """The (front speed, front acceleration) grid flattened speed-major: state
    ``s = k * accel.n + m`` is speed node ``k`` and acceleration node ``m``."""

    speed: UniformAxis
    accel: UniformAxis

    @property
    def n(self) -> int:
        return self.speed.n * self.accel.n

    @property
    def points(self) -> np.ndarray:
        """The front speed of each state (what the solver's front displacement reads)."""
        return np.repeat(self.speed.points, self.accel.n)

    def index(self, k: np.ndarray, m: np.ndarray) -> np.ndarray:
        return np.asarray(k) * self.accel.n + np.asarray(m)


@dataclass(frozen=True)
class FrontAccelChain:
    """Row-stochastic transition matrix over the (v_f, a_f) states."""

    axis: FrontStateAxis
    matrix: np.ndarray  # (S, S)
    counts: np.ndarray  # (S,) weighted number of observed transitions per row
    cycles: tuple[str, ...]


def front_accel_mps2(speed_mps: np.ndarray, time_step_s: float) -> np.ndarray:
    """Each sample's front acceleration, the change from the sample before (0 at the first)."""
    speed_mps = np.asarray(speed_mps, dtype=float)
    return np.diff(speed_mps, prepend=speed_mps[:1]) / time_step_s


def _state_weights(
    axis: FrontStateAxis, speed_mps: np.ndarray, accel_mps2: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four surrounding states of each (v_f, a_f) and their bilinear weights."""
    (k, wk), (m, wm) = axis.speed.locate(speed_mps), axis.accel.locate(accel_mps2)
    return [
        (axis.index(k + dk, m + dm), fk * fm)
        for dk, fk in ((0, 1.0 - wk), (1, wk))
        for dm, fm in ((0, 1.0 - wm), (1, wm))
    ]


def first_order_rows(
    first: FrontSpeedChain, axis: FrontStateAxis, time_step_s: float
) -> np.ndarray:
    """The first-order chain lifted to the states: from (v_k, any a_f) to v_k' with
    probability P(k' | k), at ``a_f+ = (v_k' - v_k) / dt`` (spread over its two nodes)."""
    rows = np.zeros((axis.n, axis.n))
    speeds = axis.speed.points
    for k in range(axis.speed.n):
        for k_next in np.flatnonzero(first.matrix[k]):
            accel = (speeds[k_next] - speeds[k]) / time_step_s
            m, w = axis.accel.locate(np.array(accel))
            for dm, f in ((0, 1.0 - float(w)), (1, float(w))):
                to = axis.index(k_next, int(m) + dm)
                rows[k * axis.accel.n : (k + 1) * axis.accel.n, to] += first.matrix[k, k_next] * f
    return rows


def fit_front_accel_chain(
    cycles: Sequence[DriveCycle],
    speed_axis: UniformAxis,
    time_step_s: float,
    accel_axis: UniformAxis = ACCEL_AXIS,
) -> FrontAccelChain:
    """Estimate the chain from the transitions of ``cycles`` at ``time_step_s``."""
    axis = FrontStateAxis(speed_axis, accel_axis)
    counts = np.zeros((axis.n, axis.n))
    for cycle in cycles:
        speed = cycle.resample(time_step_s).speed_mps
        accel = front_accel_mps2(speed, time_step_s)
        # (v_t, a_t) -> (v_t+1, a_t+1) from the second sample on: a_0 is not known
        now = _state_weights(axis, speed[1:-1], accel[1:-1])
        nxt = _state_weights(axis, speed[2:], accel[2:])
        for s_now, w_now in now:
            for s_next, w_next in nxt:
                np.add.at(counts, (s_now, s_next), w_now * w_next)
    first = fit_front_speed_chain(cycles, speed_axis, time_step_s)
    prior = first_order_rows(first, axis, time_step_s)
    totals = counts.sum(axis=1)
    matrix = (counts + PRIOR_TRANSITIONS * prior) / (totals + PRIOR_TRANSITIONS)[:, None]
    matrix[np.abs(matrix) < 1e-12] = 0.0
    matrix /= matrix.sum(axis=1, keepdims=True)
    return FrontAccelChain(axis, matrix, totals, tuple(c.name for c in cycles))


@dataclass
class AccelChainTable:
    """The value table V(d, v, v_f, a_f) under :class:`FrontAccelChain`, and DP-I's expected
    cost-to-go E(g, v+, v_f, a_f) over it (``g = d + v_f dt / 2 - dx``, see :mod:`.expected`)."""

    gap: UniformAxis
    speed: UniformAxis
    chain: FrontAccelChain
    value_J: np.ndarray  # (nd, nv, n_speed, n_accel)
    expected_gap: UniformAxis
    expected_J: np.ndarray  # (n_expected_gap, nv, n_speed, n_accel)
    discount: float
    metadata: dict[str, Any]

    @property
    def state_axes(self) -> tuple[UniformAxis, UniformAxis]:
        return self.chain.axis.speed, self.chain.axis.accel

    def value(self, gap_m, speed_mps, front_mps, front_accel_mps2) -> np.ndarray:
        """V at continuous states (multilinear, clamped to the axes)."""
        axes = (self.gap, self.speed, *self.state_axes)
        coords = (gap_m, speed_mps, front_mps, front_accel_mps2)
        return interp_multilinear(self.value_J, axes, coords)

    def expected(self, g_m, speed_next_mps, front_mps, front_accel_mps2) -> np.ndarray:
        """DP-I's E at continuous (g, v+, v_f, a_f), clamped to the axes."""
        axes = (self.expected_gap, self.speed, *self.state_axes)
        coords = (g_m, speed_next_mps, front_mps, front_accel_mps2)
        return interp_multilinear(self.expected_J, axes, coords)


def accel_chain_for(config: Config, train_cycles: Sequence[str]) -> FrontAccelChain:
    """The (v_f, a_f) chain of the training cycles on the table's speed axis."""
    _, speed = table_grids(config)
    cycles = [load_cycle(c) for c in train_cycles]
    return fit_front_accel_chain(cycles, speed, config.simulation.time_step_s)


def solve_accel_chain_table(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    progress: bool = True,
    start: ValueTable | None = None,
    chain: FrontAccelChain | None = None,
) -> AccelChainTable:
    """Fit the (v_f, a_f) chain to ``train_cycles`` (unless given) and solve the stationary
    DP over it with the ``[dp]`` solver settings, from ``start``'s values (the first-order
    table on the same grid, the same at every acceleration) or from zero; then tabulate
    DP-I's expectation."""
    grid = table_grid(config, models)
    chain = chain or accel_chain_for(config, train_cycles)
    initial = None if start is None else _lifted(start.value_J, chain)
    solution = solve_stationary(grid, chain, config.dp, progress, initial)  # type: ignore[arg-type]
    value, expected_gap, expected = _tabulated(
        grid.gap, grid.speed, chain, solution.value_J, config
    )
    metadata = _metadata(config, models, chain, solution, start)
    metadata["axes"]["expected_gap_m"] = expected_gap.to_dict()
    metadata["content_hash"] = _content_hash(
        {"value_J": value, "expected_J": expected, "chain_matrix": chain.matrix}
    )
    discount = config.dp.discount
    return AccelChainTable(
        grid.gap, grid.speed, chain, value, expected_gap, expected, discount, metadata
    )


def one_step_accel_table(
    first: ValueTable, chain: FrontAccelChain, config: Config
) -> AccelChainTable:
    """DP-I's expectation under the (v_f, a_f) chain over the first-order table, unsolved:
    V(d, v, v_f, a_f) is the first-order V(d, v, v_f) at every acceleration, so the chain
    looks one step ahead and the first-order chain beyond (what a C lookup could carry at
    the first-order table's size: its columns and the chain's rows)."""
    if first.front_speed != chain.axis.speed:
        raise EcoAccError("the (v_f, a_f) chain's speed axis is not the table's front-speed axis")
    lifted = _lifted(first.value_J, chain)
    value, expected_gap, expected = _tabulated(first.gap, first.speed, chain, lifted, config)
    metadata = {"kind": "ecoacc.dp_accel_one_step", "first_order_table": first.content_hash}
    return AccelChainTable(
        first.gap, first.speed, chain, value, expected_gap, expected, first.discount, metadata
    )


def _lifted(value_J: np.ndarray, chain: FrontAccelChain) -> np.ndarray:
    """A first-order V(d, v, v_f) on the chain's states: the same at every acceleration."""
    return np.repeat(value_J, chain.axis.accel.n, axis=2)


def _tabulated(
    gap: UniformAxis,
    speed: UniformAxis,
    chain: FrontAccelChain,
    value_J: np.ndarray,
    config: Config,
) -> tuple[np.ndarray, UniformAxis, np.ndarray]:
    """V over (gap, speed, state) as (d, v, v_f, a_f), DP-I's expectation's gap axis and the
    expectation as (g, v+, v_f, a_f)."""
    shape = (gap.n, speed.n, chain.axis.speed.n, chain.axis.accel.n)
    expected_gap, expected = _expected_cost_to_go(gap, speed, chain, value_J, config)
    value = np.ascontiguousarray(value_J).reshape(shape)
    return value, expected_gap, expected.reshape((expected_gap.n, *shape[1:]))


def _metadata(
    config: Config,
    models: Models,
    chain: FrontAccelChain,
    solution: StationarySolution,
    start: ValueTable | None,
) -> dict[str, Any]:
    gap, speed = table_grids(config)
    return {
        "kind": "ecoacc.dp_accel_chain_table",
        "format": FORMAT_VERSION,
        "toolkit_version": __version__,
        "axes": {
            "gap_m": gap.to_dict(),
            "speed_mps": speed.to_dict(),
            "front_speed_mps": chain.axis.speed.to_dict(),
            "front_accel_mps2": chain.axis.accel.to_dict(),
        },
        "train_cycles": list(chain.cycles),
        "discount": config.dp.discount,
        "prior_transitions": PRIOR_TRANSITIONS,
        "start": "zero" if start is None else f"first-order table {start.content_hash[:12]}",
        "convergence": {
            "iterations": solution.iterations,
            "sweeps": solution.sweeps,
            "residual_J": solution.residual_J,
            "converged": solution.converged,
            "seconds": solution.seconds,
        },
        "inputs_hash": accel_inputs_hash(config, models, chain),
    }


def _content_hash(arrays: dict[str, np.ndarray]) -> str:
    """The hash of the table's values, expectation and chain."""
    digest = hashlib.sha256()
    for name in ("value_J", "expected_J", "chain_matrix"):
        digest.update(np.ascontiguousarray(arrays[name]).tobytes())
    return digest.hexdigest()


def accel_inputs_hash(config: Config, models: Models, chain: FrontAccelChain) -> str:
    """What the 4-D table depends on: the first-order table's inputs (its grid, problem
    and solver), this chain and the format."""
    first = training_chain(config, chain.cycles)
    digest = hashlib.sha256(inputs_hash(config, models, first).encode())
    digest.update(f"{FORMAT_VERSION} {PRIOR_TRANSITIONS} {chain.axis}".encode())
    digest.update(np.ascontiguousarray(chain.matrix).tobytes())
    return digest.hexdigest()


def _table_path(folder: Path, train_cycles: Sequence[str], key: str) -> Path:
    return folder / f"accel_chain_table-{'+'.join(train_cycles)}-{key[:12]}.npz"


def save_accel_chain_table(table: AccelChainTable, folder: str | Path) -> Path:
    """Write ``<stem>.npz`` and ``<stem>.json`` atomically; returns the npz path."""
    npz = _table_path(Path(folder), table.chain.cycles, table.metadata["inputs_hash"])
    arrays = {
        "value_J": table.value_J,
        "expected_J": table.expected_J,
        "chain_matrix": table.chain.matrix,
        "chain_counts": table.chain.counts,
    }
    return write_table_files(npz, arrays, table.metadata)


def load_accel_chain_table(npz_path: str | Path) -> AccelChainTable:
    """Read a table written by :func:`save_accel_chain_table`, checking its content hash."""
    npz_path = Path(npz_path)
    metadata, arrays = read_table_files(npz_path, "the (v_f, a_f) table")
    if _content_hash(arrays) != metadata.get("content_hash"):
        raise EcoAccError(f"{npz_path}: content hash mismatch (corrupted or edited table)")
    axes = {k: UniformAxis(**v) for k, v in metadata["axes"].items()}
    state = FrontStateAxis(axes["front_speed_mps"], axes["front_accel_mps2"])
    chain = FrontAccelChain(
        state, arrays["chain_matrix"], arrays["chain_counts"], tuple(metadata["train_cycles"])
    )
    return AccelChainTable(
        axes["gap_m"],
        axes["speed_mps"],
        chain,
        arrays["value_J"],
        axes["expected_gap_m"],
        arrays["expected_J"],
        float(metadata["discount"]),
        metadata,
    )


def ensure_accel_chain_table(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    folder: str | Path,
    progress: bool = True,
) -> AccelChainTable:
    """The (v_f, a_f) table for these inputs: loaded from ``folder`` if there, else solved
    from the first-order table (found or solved there too) and saved."""
    chain = accel_chain_for(config, train_cycles)
    path = _table_path(Path(folder), chain.cycles, accel_inputs_hash(config, models, chain))
    if path.is_file():
        return load_accel_chain_table(path)
    start = ensure_value_table(config, models, train_cycles, folder, progress)
    table = solve_accel_chain_table(config, models, train_cycles, progress, start, chain)
    save_accel_chain_table(table, folder)
    return table


def _expected_cost_to_go(
    gap: UniformAxis,
    speed: UniformAxis,
    chain: FrontAccelChain,
    value_J: np.ndarray,
    config: Config,
) -> tuple[UniformAxis, np.ndarray]:
    """E(g, v+, s) = sum_s' P(s' | s) V(g + v_f,s' dt / 2, v+, s') on V's speed grid and a
    gap axis extended as DP-I's (:func:`.expected.extended_gap_axis`); ``value_J`` is
    (gap, speed, state)."""
    dt = config.simulation.time_step_s
    e_gap = extended_gap_axis(gap, chain.axis.speed.max, dt)
    g = e_gap.points[:, None]
    v_next = speed.points[None, :]
    columns = np.zeros((e_gap.n, speed.n, chain.axis.n))
    front = chain.axis.points
    reached = np.flatnonzero(chain.matrix.any(axis=0))
    for to in reached:
        gap_next = g + 0.5 * front[to] * dt
        k, w = gap.locate(gap_next[:, 0])
        slice_J = value_J[:, :, to]
        raw = (1.0 - w)[:, None] * slice_J[k] + w[:, None] * slice_J[k + 1]
        columns[:, :, to] = capped_value_J(raw, config.constraints, gap_next, v_next)
    expected = columns.reshape(-1, chain.axis.n) @ chain.matrix.T
    return e_gap, expected.reshape(e_gap.n, speed.n, chain.axis.n)


class AccelChainDp1(DpForward1Policy):
    """DP-I over the (v_f, a_f) table: the expectation of its own chain from the front
    car's measured speed and last change (named ``dp1`` as the policy it stands for)."""

    def __init__(self, table: AccelChainTable, models: Models, config: Config) -> None:
        dp = config.dp
        _TableLookAhead.__init__(
            self, table, models, config, dp.forward_speed_step_mps, dp.forward_refine_step_mps
        )  # type: ignore[arg-type]
        self.lookup_gap_top_m = table.expected_gap.max
        self.front_accel_mps2 = 0.0
        self.last_front_mps: float | None = None

    def reset(self) -> None:
        self.front_accel_mps2, self.last_front_mps = 0.0, None

    def act(self, obs: Observation) -> Action:
        vf = float(np.clip(obs.front_speed_mps, 0.0, self.speed_max))
        before = vf if self.last_front_mps is None else self.last_front_mps
        self.front_accel_mps2, self.last_front_mps = (vf - before) / self.dt, vf
        return super().act(obs)

    def lookup(self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray) -> np.ndarray:
        accel = np.full(np.shape(front_mps), self.front_accel_mps2)
        return self.table.expected(gap_m, speed_mps, front_mps, accel)


class AccelChainDp2(DpForward2Policy):
    """DP-II over the (v_f, a_f) table: the predicted front speeds two steps ahead, and the
    predicted last change there, index the table (named ``dp2``)."""

    def __init__(
        self, table: AccelChainTable, models: Models, config: Config, train_cycles: Sequence[str]
    ) -> None:
        dp = config.dp
        _TableLookAhead.__init__(
            self, table, models, config, dp.forward2_speed_step_mps, dp.forward2_refine_step_mps
        )  # type: ignore[arg-type]
        self.predictor = front_predictor(config, train_cycles, horizon_steps=2)
        self.front_history_mps: list[float] = []
        self.front_accel_mps2 = 0.0  # predicted, at the end of the look-ahead

    def front_path(self, obs: Observation, vf: float) -> tuple[float, float, float]:
        path = super().front_path(obs, vf)
        self.front_accel_mps2 = (path[2] - path[1]) / self.dt
        return path

    def lookup(self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray) -> np.ndarray:
        accel = np.full(np.shape(front_mps), self.front_accel_mps2)
        return self.table.value(gap_m, speed_mps, front_mps, accel)
