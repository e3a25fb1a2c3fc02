"""Front-speed transition model: a Markov chain P(v_f+ | v_f) on the speed grid.

Estimated from drive cycles resampled at the control step: each observed
transition (v_f, v_f+) is spread over the four surrounding grid pairs with
linear weights, so the chain keeps the mean drift of the data; a speed never
seen in the data keeps its speed (P(v_f | v_f) = 1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..cycles import DriveCycle
from .grid import UniformAxis


@dataclass(frozen=True)
class FrontSpeedChain:
    """Row-stochastic transition matrix over the front-speed grid."""

    axis: UniformAxis
    matrix: np.ndarray  # (n, n): matrix[l, l+] = P(v_f+ = grid[l+] | v_f = grid[l])
    counts: np.ndarray  # (n,) weighted number of observed transitions per row
    cycles: tuple[str, ...]

    @property
    def offsets(self) -> np.ndarray:
        """Every index change l+ - l with non-zero probability somewhere, ascending."""
        rows, cols = np.nonzero(self.matrix)
        return np.unique(cols - rows)

    def row(self, front_speed_mps: float) -> np.ndarray:
        """P(v_f+ | v_f) for an off-grid v_f: the two neighbouring rows blended linearly."""
        k, w = self.axis.locate(np.asarray(front_speed_mps))
        return (1.0 - w) * self.matrix[k] + w * self.matrix[k + 1]


def fit_front_speed_chain(
    cycles: Sequence[DriveCycle], axis: UniformAxis, time_step_s: float
) -> FrontSpeedChain:
    """Estimate the chain from the transitions of ``cycles`` at ``time_step_s``."""
    counts = np.zeros((axis.n, axis.n))
    for cycle in cycles:
        speed = cycle.resample(time_step_s).speed_mps
        k, w = axis.locate(speed)
        for a_now, w_now in ((k[:-1], 1.0 - w[:-1]), (k[:-1] + 1, w[:-1])):
            for a_next, w_next in ((k[1:], 1.0 - w[1:]), (k[1:] + 1, w[1:])):
                np.add.at(counts, (a_now, a_next), w_now * w_next)
    totals = counts.sum(axis=1)
    matrix = np.where(totals[:, None] > 0, counts / np.maximum(totals, 1e-300)[:, None], 0.0)
    unseen = totals <= 0
    matrix[unseen, unseen] = 1.0
    matrix[np.abs(matrix) < 1e-12] = 0.0
    matrix /= matrix.sum(axis=1, keepdims=True)
    return FrontSpeedChain(axis, matrix, totals, tuple(c.name for c in cycles))
