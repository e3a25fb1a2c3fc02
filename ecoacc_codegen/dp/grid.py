"""Uniform grid axes (min, step, n) and linear interpolation on them.

Uniform axes need no breakpoint search (index = (x - min) / step), which is
what the exported C does too.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class UniformAxis:
    """Grid points ``min + i * step`` for ``i = 0 .. n-1``."""

    min: float
    step: float
    n: int

    @classmethod
    def spanning(cls, low: float, high: float, step: float) -> UniformAxis:
        """The axis from ``low`` to ``high`` (both grid points), its step at most ``step``."""
        n = max(2, math.ceil((high - low) / step - 1e-9) + 1)
        return cls(float(low), (high - low) / (n - 1), n)

    @property
    def max(self) -> float:
        return self.min + self.step * (self.n - 1)

    @property
    def points(self) -> np.ndarray:
        return self.min + self.step * np.arange(self.n)

    def locate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell index ``k`` in [0, n-2] and weight ``w`` in [0, 1] of ``x``, clamped to the axis."""
        pos = np.clip((np.asarray(x, float) - self.min) / self.step, 0.0, self.n - 1)
        k = np.minimum(np.floor(pos).astype(np.intp), self.n - 2)
        return k, pos - k

    def to_dict(self) -> dict[str, float | int]:
        return {"min": self.min, "step": self.step, "n": self.n}


def interp_trilinear(
    table: np.ndarray,
    axes: tuple[UniformAxis, UniformAxis, UniformAxis],
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
) -> np.ndarray:
    """Trilinear interpolation of a 3-D table at points (x, y, z), clamped at the borders."""
    return interp_multilinear(table, axes, (x, y, z))


def interp_multilinear(
    table: np.ndarray, axes: Sequence[UniformAxis], coordinates: Sequence[np.ndarray]
) -> np.ndarray:
    """Multilinear interpolation of an n-D table (one axis and one coordinate array per
    dimension), clamped at the borders; the corners are summed in index order, the last
    axis fastest."""
    cells = [a.locate(c) for a, c in zip(axes, coordinates, strict=True)]
    out = 0.0
    for corner in itertools.product((0, 1), repeat=len(cells)):
        factor = 1.0
        index = []
        for up, (k, w) in zip(corner, cells, strict=True):
            factor = factor * (w if up else 1.0 - w)
            index.append(k + up)
        out = out + factor * table[tuple(index)]
    return np.asarray(out)
