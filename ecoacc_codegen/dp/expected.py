"""DP-Forward I's expected cost-to-go as a table of its own: one lookup per candidate.

DP-I charges a candidate next speed ``v+`` with ``E[V'(d+, v+, v_f+)]`` over the
chain's front-speed transitions, ``d+ = d + (v_f + v_f+) dt / 2 - dx`` (``V'``: the
value with the infeasible cost outside the feasible set). Split the gap update into
what the host knows before the front car moves, ``g = d + v_f dt / 2 - dx``, and the
front car's half of its next speed; then the expectation depends on three numbers,

    E(g, v+, v_f) = sum_l P(v_f,l | v_f) V'(g + v_f,l dt / 2, v+, v_f,l),

and is tabulated once on V's speed grids and a gap axis that reaches ``v_max dt / 2``
below V's and one gap step above it (both ends are then wholly infeasible, so a
lookup clamped there stays infeasible; with a priced far limit the top end is priced
instead, and DP-I adds the price per metre beyond it). Along ``v_f`` the table is exact (the chain's
row for an off-grid ``v_f`` blends two rows linearly, as the interpolation does);
along ``g`` and ``v+`` it interpolates what was a sum of interpolations.

What it buys on the target: DP-I's step does one table lookup per candidate instead
of one per candidate and transition (up to 12).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from ..config import Config
from .grid import UniformAxis, interp_trilinear
from .moves import capped_value_J
from .table import ValueTable


@dataclass(frozen=True)
class ExpectedValueTable:
    """``E(g, v+, v_f)`` on uniform axes; J, the infeasible cost where no move recovers."""

    gap: UniformAxis  # g = d + v_f dt / 2 - dx, m
    speed: UniformAxis  # v+, m/s
    front_speed: UniformAxis  # v_f now, m/s
    value_J: np.ndarray  # (n_gap, n_speed, n_front)
    source_hash: str  # content hash of the value table it was computed from

    @property
    def axes(self) -> tuple[UniformAxis, UniformAxis, UniformAxis]:
        return self.gap, self.speed, self.front_speed

    @property
    def content_hash(self) -> str:
        digest = hashlib.sha256(self.source_hash.encode())
        digest.update(np.ascontiguousarray(self.value_J).tobytes())
        return digest.hexdigest()


def expected_gap_axis(table: ValueTable, time_step_s: float) -> UniformAxis:
    """V's gap grid, extended down by the front car's largest half step and up by one step."""
    return extended_gap_axis(table.gap, table.chain.axis.max, time_step_s)


def extended_gap_axis(gap: UniformAxis, front_max_mps: float, time_step_s: float) -> UniformAxis:
    """``gap`` extended down by a front car's largest half step (at ``front_max_mps``) and up
    by one step: the axis of an expected cost-to-go."""
    below = math.ceil(0.5 * front_max_mps * time_step_s / gap.step - 1e-9)
    return UniformAxis(gap.min - below * gap.step, gap.step, gap.n + below + 1)


def expected_value_table(table: ValueTable, config: Config) -> ExpectedValueTable:
    """Tabulate DP-I's expected cost-to-go from the value table (float64)."""
    dt = config.simulation.time_step_s
    gap = expected_gap_axis(table, dt)
    front_axis = table.chain.axis  # E's rows are the chain's rows
    shape = (gap.n, table.speed.n, 1)
    g = np.broadcast_to(gap.points[:, None, None], shape)
    v_next = np.broadcast_to(table.speed.points[None, :, None], shape)
    out = np.zeros((gap.n, table.speed.n, front_axis.n))
    chain = table.chain.matrix  # [from, to]
    for to, front_next in enumerate(front_axis.points):
        p = chain[:, to]
        if not p.any():
            continue
        gap_next = g + 0.5 * front_next * dt
        front = np.full(shape, front_next)
        raw = interp_trilinear(table.value_J, table.axes, gap_next, v_next, front)
        out += capped_value_J(raw, config.constraints, gap_next, v_next) * p[None, None, :]
    return ExpectedValueTable(gap, table.speed, front_axis, out, table.content_hash)
