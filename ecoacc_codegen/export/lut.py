"""The DP value table as a compact C lookup table: storage types and resampling.

Two layouts, both on uniform axes (min, step, n) with clamping at the borders:

- ``dense`` (the table as solved): one array, infeasible states hold the
  infeasible cost (``uint16``: code 65535), trilinear interpolation exactly as
  :func:`ecoacc_codegen.dp.grid.interp_trilinear` does it.
- ``split`` (``--table-grid``, a coarser grid): the infeasibility barrier is
  what a coarse grid blurs most (trilinear blending of the infeasible cost over
  a wider cell pushes the controller away from the constraint), so it is kept
  at the solved resolution as two small index tables: per (speed, front speed)
  of the solved grid, the first and last feasible gap index (the feasible set
  is an interval along the gap in every column; checked). The value itself is
  stored on the coarse grid, and ``V = (1 - w) V_coarse + w V_infeasible`` with ``w``
  the trilinear weight of the solved grid's infeasible corners around the state.
  Next to the barrier each column's value rises steeply over a few cells (the
  *soft barrier*: the chance of crossing it), which a coarse grid would smear over
  a whole coarse cell; so the coarse grid samples each column with its soft-barrier
  cells (``barrier_cells`` = (below, above) in cells of the solved grid) and every
  infeasible cell replaced by the straight continuation of the column's interior.
  A fitted quadratic trend is taken out before the coarse grid and added back as
  the solved grid's trilinear interpolation reads it (:func:`solved_trend`): on the
  solved grid the split layout reads exactly the solved table.

Storage: ``float64``, ``float32`` or ``uint16`` (``value = offset + scale * code``
over the values up to ``cap``; larger feasible values, the states next to the
infeasible set, saturate at the cap). :meth:`TableExport.lookup` is the lookup
exactly as the C code does it, so the Python controllers can be run on it for
the golden data and for the closed-loop cost of the compression.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dp.grid import UniformAxis, interp_trilinear
from ..dp.moves import INFEASIBLE_COST_J, INFEASIBLE_THRESHOLD_J
from ..dp.table import ValueTable
from ..errors import EcoAccError
from ..numerics import lstsq_deterministic

STORAGE_TYPES = {"float64": ("double", 8), "float32": ("float", 4), "uint16": ("uint16_t", 2)}
UINT16_INFEASIBLE = 0xFFFF
UINT16_MAX_CODE = 0xFFFE
#: uint16 range: values up to this share of the infeasible cost are coded exactly.
UINT16_CAP_SHARE = 0.02
#: The feasibility index tables (split layout): int16 first/last feasible gap index.
BOUND_BYTES = 2
#: Split layout: the soft-barrier cells (below, above) a coarse grid does not sample.
DEFAULT_BARRIER_CELLS = (3, 8)
#: Split layout: the slope of a column's continuation is taken over this many cells.
SLOPE_CELLS = 4

Axes = tuple[UniformAxis, UniformAxis, UniformAxis]


@dataclass(frozen=True)
class FeasibleGaps:
    """Per (speed, front speed) of the solved grid: first and last feasible gap index."""

    axes: Axes  # the solved grid
    first: np.ndarray  # (nv, nvf) int16; an empty column has first > last
    last: np.ndarray

    @property
    def rom_bytes(self) -> int:
        return int((self.first.size + self.last.size) * BOUND_BYTES)

    def infeasible_weight(self, gap_m, speed_mps, front_mps) -> np.ndarray:
        """Trilinear weight of the solved grid's infeasible corners around each state."""
        (i, wx), (j, wy), (k, wz) = (
            a.locate(c) for a, c in zip(self.axes, (gap_m, speed_mps, front_mps), strict=True)
        )
        out = 0.0
        for di, fx in ((0, 1.0 - wx), (1, wx)):
            for dj, fy in ((0, 1.0 - wy), (1, wy)):
                for dk, fz in ((0, 1.0 - wz), (1, wz)):
                    first, last = self.first[j + dj, k + dk], self.last[j + dj, k + dk]
                    bad = (i + di < first) | (i + di > last)
                    out = out + np.where(bad, fx * fy * fz, 0.0)
        return np.asarray(out)


@dataclass(frozen=True)
class TableExport:
    """A value table ready to be written as C: axes, storage and the coded data."""

    axes: Axes
    storage: str
    codes: np.ndarray  # what the C array holds (float64, float32 or uint16)
    offset_J: float = 0.0
    scale_J: float = 1.0
    source_hash: str = ""
    feasible: FeasibleGaps | None = None  # split layout only
    #: split layout: the stored values are V - (q_d d^2 + q_v v^2 + q_f v_f^2), J
    quadratic_J: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: split layout: the soft-barrier cells (below, above) the coarse values continue over
    barrier_cells: tuple[int, int] = (0, 0)

    @property
    def layout(self) -> str:
        return "dense" if self.feasible is None else "split"

    @property
    def ctype(self) -> str:
        return STORAGE_TYPES[self.storage][0]

    @property
    def rom_bytes(self) -> int:
        values = int(self.codes.size * STORAGE_TYPES[self.storage][1])
        return values + (self.feasible.rom_bytes if self.feasible is not None else 0)

    def dequantised(self) -> np.ndarray:
        """The stored values in J, as the C lookup decodes them (float64)."""
        if self.storage != "uint16":
            return self.codes.astype(np.float64)
        values = self.offset_J + self.scale_J * self.codes.astype(np.float64)
        return np.where(self.codes == UINT16_INFEASIBLE, INFEASIBLE_COST_J, values)

    def lookup(self, gap_m, speed_mps, front_mps) -> np.ndarray:
        """The value at continuous states, computed as the exported C computes it."""
        values = interp_trilinear(self.dequantised(), self.axes, gap_m, speed_mps, front_mps)
        if self.feasible is None:
            return values
        gap_m, speed_mps, front_mps = (
            np.clip(np.asarray(x, float), a.min, a.max)
            for x, a in zip((gap_m, speed_mps, front_mps), self.axes, strict=True)
        )
        values = values + solved_trend(
            self.quadratic_J, self.feasible.axes, gap_m, speed_mps, front_mps
        )
        w = self.feasible.infeasible_weight(gap_m, speed_mps, front_mps)
        return (1.0 - w) * values + w * INFEASIBLE_COST_J

    def attach(self, policy):
        """``policy`` (a DP look-ahead) reading this exported table instead of its own."""
        policy.lookup = self.lookup
        policy.lookup_gap_top_m = self.axes[0].max
        return policy


def build_table_export(
    table: ValueTable,
    storage: str,
    grid: tuple[float, ...] | None = None,
    barrier_cells: tuple[int, int] = DEFAULT_BARRIER_CELLS,
) -> TableExport:
    """Code the table; ``grid`` = (gap step m, speed step m/s[, front speed step m/s]):
    the split layout on that coarser grid, its soft barrier ``barrier_cells`` wide."""
    if storage not in STORAGE_TYPES:
        raise EcoAccError(f"table storage must be one of {', '.join(STORAGE_TYPES)}, not {storage}")
    if grid is None:
        return _coded(table.axes, table.value_J, storage, table.content_hash)
    check_grid_request(grid, (table.gap.step, table.speed.step))
    axes = resampled_axes(table, *grid)
    quadratic = quadratic_trend(table)
    values = _resample_continued(table, axes, quadratic, barrier_cells)
    split = {
        "feasible": feasible_gaps(table),
        "quadratic_J": quadratic,
        "barrier_cells": tuple(barrier_cells),
    }
    return _coded(axes, values, storage, table.content_hash, **split)


def _coded(axes: Axes, values: np.ndarray, storage: str, source_hash: str, **split) -> TableExport:
    if storage == "uint16":
        return _uint16_export(axes, values, source_hash, **split)
    dtype = np.float64 if storage == "float64" else np.float32
    return TableExport(axes, storage, values.astype(dtype), source_hash=source_hash, **split)


def quadratic_trend(table: ValueTable) -> tuple[float, float, float]:
    """Least-squares ``q_d d^2 + q_v v^2 + q_f v_f^2`` of the feasible values (with linear
    and v v_f terms in the fit, not kept: trilinear interpolation reproduces those exactly),
    taken out before a coarse grid: the curvature (kinetic energy ~ v^2 above all) is what
    linear interpolation gets wrong."""
    g, s, f = np.meshgrid(*(a.points for a in table.axes), indexing="ij")
    ok = table.value_J < UINT16_CAP_SHARE * INFEASIBLE_COST_J
    cols = [g * g, s * s, f * f, g, s, f, s * f, np.ones_like(g)]
    design = np.stack([c[ok] for c in cols], axis=1)
    coeffs = lstsq_deterministic(design, table.value_J[ok])
    return float(coeffs[0]), float(coeffs[1]), float(coeffs[2])


def check_grid_request(grid: tuple[float, ...], solved: tuple[float, float]) -> None:
    """Resampling can only coarsen: refuse a grid finer than the solved one."""
    gap_step, *speed_steps = grid
    gap_solved, speed_solved = solved
    if not (gap_step >= gap_solved - 1e-9 and min(speed_steps) >= speed_solved - 1e-9):
        steps = " x ".join(f"{x:g}" for x in grid)
        raise EcoAccError(
            f"table grid {steps} is finer than the solved table "
            f"({gap_solved:g} m x {speed_solved:g} m/s): only coarser grids are possible"
        )


def resampled_axes(
    table: ValueTable, gap_step_m: float, speed_step_mps: float, front_step_mps: float | None = None
) -> Axes:
    gap, speed, front = table.axes
    return (
        UniformAxis.spanning(gap.min, gap.max, gap_step_m),
        UniformAxis.spanning(speed.min, speed.max, speed_step_mps),
        UniformAxis.spanning(front.min, front.max, front_step_mps or speed_step_mps),
    )


def feasible_gaps(table: ValueTable) -> FeasibleGaps:
    """The feasible set as gap-index intervals; refuses a table where it is not one."""
    feasible = table.value_J < INFEASIBLE_THRESHOLD_J
    n = feasible.shape[0]
    any_feasible = feasible.any(axis=0)
    first = np.where(any_feasible, np.argmax(feasible, axis=0), n)
    last = np.where(any_feasible, n - 1 - np.argmax(feasible[::-1], axis=0), -1)
    index = np.arange(n)[:, None, None]
    if not np.array_equal((index >= first) & (index <= last), feasible):
        raise EcoAccError(
            "the table's feasible set is not an interval along the gap: "
            "use the solved grid (no --table-grid)"
        )
    return FeasibleGaps(table.axes, first.astype(np.int16), last.astype(np.int16))


def _resample_continued(
    table: ValueTable, axes: Axes, quadratic, barrier_cells: tuple[int, int]
) -> np.ndarray:
    """The columns continued over their soft barriers (:func:`continued_columns`), less the
    quadratic trend, resampled onto ``axes``."""
    cap = UINT16_CAP_SHARE * INFEASIBLE_COST_J
    continued = continued_columns(table.value_J, barrier_cells)
    continued = np.where(np.isnan(continued), cap, continued)  # no feasible state at all
    fine = np.meshgrid(*(a.points for a in table.axes), indexing="ij")
    residual = np.minimum(continued, cap) - _quadratic(quadratic, *fine)
    coarse = np.meshgrid(*(a.points for a in axes), indexing="ij")
    return np.asarray(interp_trilinear(residual, table.axes, *coarse))


def continued_columns(values_J: np.ndarray, barrier_cells: tuple[int, int]) -> np.ndarray:
    """Each gap column with the ``barrier_cells`` (below, above) next to the ends of its
    feasible interval, and every infeasible cell, replaced by the straight line through the
    column's interior values (slope over :data:`SLOPE_CELLS` cells), never below the
    table's smallest feasible value; NaN where a column has no feasible state. A column too
    short for the soft barrier keeps its own ends."""
    n = values_J.shape[0]
    feasible = values_J < INFEASIBLE_THRESHOLD_J
    first = np.argmax(feasible, axis=0)
    last = n - 1 - np.argmax(feasible[::-1], axis=0)
    below, above = barrier_cells
    low, high = first + below, last - above
    short = high - low < SLOPE_CELLS
    low, high = np.where(short, first, low), np.where(short, last, high)
    cells = np.clip(np.minimum(SLOPE_CELLS, high - low), 1, None)

    def at(index):
        return np.take_along_axis(values_J, np.clip(index, 0, n - 1)[None], axis=0)[0]

    slope_low = np.where(high > low, (at(low + cells) - at(low)) / cells, 0.0)
    slope_high = np.where(high > low, (at(high) - at(high - cells)) / cells, 0.0)
    index = np.arange(n)[:, None, None]
    out = np.where(index < low, at(low) + slope_low * (index - low), values_J)
    out = np.where(index > high, at(high) + slope_high * (index - high), out)
    out = np.maximum(out, values_J[feasible].min()) if feasible.any() else out
    return np.where(feasible.any(axis=0)[None], out, np.nan)


def solved_trend(q, solved: Axes, gap_m, speed_mps, front_mps) -> np.ndarray:
    """The quadratic trend as the solved grid's trilinear interpolation reads it: per axis
    ``q x^2`` plus ``q h^2 w (1 - w)`` (the chord's excess over the parabola, ``h`` the solved
    step, ``w`` the weight in the solved cell), so that the split layout on the solved grid
    reads exactly the solved table and a coarse grid differs from it only where it is coarse."""
    out = 0.0
    for coeff, axis, x in zip(q, solved, (gap_m, speed_mps, front_mps), strict=True):
        _, w = axis.locate(x)
        out = out + coeff * (x * x + axis.step * axis.step * w * (1.0 - w))
    return np.asarray(out)


def _quadratic(q, gap_m, speed_mps, front_mps):
    return q[0] * gap_m * gap_m + q[1] * speed_mps * speed_mps + q[2] * front_mps * front_mps


def _uint16_export(axes, values: np.ndarray, source_hash: str, **split) -> TableExport:
    ok = values < INFEASIBLE_THRESHOLD_J
    if not ok.any():
        raise EcoAccError("the value table has no feasible state")
    low = float(values[ok].min())
    cap = max(UINT16_CAP_SHARE * INFEASIBLE_COST_J, low + 1.0)
    scale = (cap - low) / UINT16_MAX_CODE
    codes = np.rint((np.minimum(values, cap) - low) / scale)
    codes = np.where(ok, np.clip(codes, 0, UINT16_MAX_CODE), UINT16_INFEASIBLE)
    return TableExport(axes, "uint16", codes.astype(np.uint16), low, scale, source_hash, **split)


def table_errors(export: TableExport, table: ValueTable) -> dict[str, float]:
    """The exported table against the float64 one at the solved grid points.

    Max and mean |error| (J) over the states whose value is in the coded range
    (below ``UINT16_CAP_SHARE`` of the infeasible cost, for every storage, so the
    figures compare); how many feasible states lie above it (saturated in uint16:
    states next to the infeasible set); and how many states changed feasibility.
    """
    g, s, f = np.meshgrid(*(a.points for a in table.axes), indexing="ij")
    got = export.lookup(g, s, f)
    want = table.value_J
    cap = UINT16_CAP_SHARE * INFEASIBLE_COST_J
    coded = (want < cap) & (got < INFEASIBLE_THRESHOLD_J)
    err = np.abs(got - want)[coded]
    feasible = want < INFEASIBLE_THRESHOLD_J
    flips = int(np.sum((got < INFEASIBLE_THRESHOLD_J) != feasible))
    return {
        "max_abs_error_J": float(err.max()) if err.size else 0.0,
        "mean_abs_error_J": float(err.mean()) if err.size else 0.0,
        "compared_points": int(coded.sum()),
        "above_coded_range_points": int(np.sum(feasible & (want >= cap))),
        "feasibility_flips": flips,
    }
