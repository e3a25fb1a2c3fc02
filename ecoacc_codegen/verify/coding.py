"""The exported tables' coding, chosen for the vehicle at hand by its closed loop.

A coarse grid and a narrow storage type cost a DP controller some efficiency, and how
much depends on the car: a coding measured on one car says nothing about another. So
for each export the candidate codings (:data:`CANDIDATE_GRIDS`, uint16 in the split
layout, each grid with the soft-barrier widths of :data:`BARRIER_CELLS`) within the ROM
budget are tried from the smallest up: DP-I on its coded expected cost-to-go and DP-II on
the coded value table drive the three cycles (paper protocol), and the first candidate
that keeps both within :data:`TOLERANCE_PCT` of the float64 tables on every cycle is
taken. If none does, the one closest to float64 is taken and a warning says so.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..config import Config
from ..dp.expected import ExpectedValueTable
from ..dp.table import ValueTable
from ..export.lut import DEFAULT_BARRIER_CELLS, TableExport, build_table_export
from ..model import Models
from ..policies import ExportTable, PolicyKind, exported_specs
from .closed_loop import CYCLES, closed_loop_km_per_kwh

_log = logging.getLogger(__name__)

#: Candidate grids (gap m, speed m/s, front speed m/s) for a gap window of
#: :data:`REFERENCE_GAP_MAX_M`; a narrower or wider window scales the gap steps with it
#: (:func:`candidate_grids`). Only those coarser than the solved table and within the ROM
#: budget are tried, from the smallest ROM up. The last one trades the front speed's
#: resolution for the gap's (half the gap step, twice the front speed step of the first).
REFERENCE_GAP_MAX_M = 2000.0
CANDIDATE_GRIDS = (
    (70.0, 1.0, 2.0),
    (65.0, 1.0, 2.0),
    (60.0, 1.0, 2.0),
    (55.0, 1.0, 2.0),
    (50.0, 1.0, 2.0),
    (45.0, 1.0, 2.0),
    (40.0, 1.0, 2.0),
    (35.0, 1.0, 4.0),
)
#: The soft-barrier widths (cells below, above; :func:`.lut.continued_columns`) tried on
#: each grid, in this order.
BARRIER_CELLS = (DEFAULT_BARRIER_CELLS, (3, 7), (2, 10))
#: The largest change of km/kWh against the float64 tables a coding may cost, %.
TOLERANCE_PCT = 0.2
#: ROM per exported table (the value table, DP-I's expected cost-to-go), bytes.
ROM_BUDGET_BYTES = 65_536


@dataclass
class Coding:
    """The chosen coding, its exports and what every tried candidate measured."""

    grid: tuple[float, ...] | None
    value_export: TableExport
    expected_export: TableExport
    within_tolerance: bool
    tried: list[dict[str, Any]] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        return {
            "rule": f"smallest candidate with DP-I and DP-II within {TOLERANCE_PCT} % of the "
            f"float64 tables on {', '.join(CYCLES)} (paper protocol), each table at most "
            f"{ROM_BUDGET_BYTES} bytes",
            "chosen_grid": list(self.grid) if self.grid else None,
            "chosen_barrier_cells": list(self.value_export.barrier_cells) if self.grid else None,
            "within_tolerance": self.within_tolerance,
            "candidates": self.tried,
        }


def choose_coding(
    table: ValueTable,
    expected: ExpectedValueTable,
    models: Models,
    config: Config,
    storage: str,
    progress: Callable[[str], None],
) -> Coding:
    """The smallest candidate within tolerance, else the closest one (with a warning)."""
    candidates = _candidates(table, expected, storage)
    if not candidates:
        _log.warning(
            "no candidate table coding fits %d bytes for this table: exported as solved",
            ROM_BUDGET_BYTES,
        )
        value = build_table_export(table, storage)
        return Coding(None, value, build_table_export(expected, storage), False)
    baseline = float64_km_per_kwh(table, models, config)
    best: Coding | None = None
    worst_change = float("inf")
    tried: list[dict[str, Any]] = []
    for grid, value, coded_expected in candidates:
        changes = coding_changes(table, value, coded_expected, models, config, baseline)
        largest = max(abs(c) for per_cycle in changes.values() for c in per_cycle.values())
        tried.append(
            {
                "grid": list(grid),
                "barrier_cells": list(value.barrier_cells),
                "rom_bytes": [value.rom_bytes, coded_expected.rom_bytes],
                "change_pct": changes,
                "largest_change_pct": largest,
            }
        )
        progress(
            f"  table coding {_name(grid, value)}: "
            f"{max(value.rom_bytes, coded_expected.rom_bytes)} "
            f"bytes per table, largest km/kWh change {largest:.3f} %"
        )
        if largest <= TOLERANCE_PCT:
            return Coding(grid, value, coded_expected, True, tried)
        if largest < worst_change:
            worst_change = largest
            best = Coding(grid, value, coded_expected, False)
    assert best is not None
    best.tried = tried
    _log.warning(
        "no table coding within %d bytes keeps DP-I and DP-II within %.1f %% of the float64 "
        "tables for this vehicle: exporting %s, which changes km/kWh by up to %.2f %%",
        ROM_BUDGET_BYTES,
        TOLERANCE_PCT,
        _name(best.grid, best.value_export),
        worst_change,
    )
    return best


def candidate_grids(gap_max_m: float) -> list[tuple[float, ...]]:
    """:data:`CANDIDATE_GRIDS` with the gap steps scaled to a window of ``gap_max_m``."""
    scale = gap_max_m / REFERENCE_GAP_MAX_M
    return [(gap * scale, *steps) for gap, *steps in CANDIDATE_GRIDS]


def _candidates(
    table: ValueTable, expected: ExpectedValueTable, storage: str
) -> list[tuple[tuple[float, ...], TableExport, TableExport]]:
    """(grid, coded V, coded E) for the candidates that fit, smallest ROM first."""
    out = []
    for grid in candidate_grids(table.gap.max):
        if grid[0] < table.gap.step - 1e-9 or min(grid[1:]) < table.speed.step - 1e-9:
            continue
        for cells in BARRIER_CELLS:
            value = build_table_export(table, storage, grid, cells)
            coded_expected = build_table_export(expected, storage, grid, cells)
            if max(value.rom_bytes, coded_expected.rom_bytes) <= ROM_BUDGET_BYTES:
                out.append((grid, value, coded_expected))
    return sorted(out, key=lambda c: c[1].rom_bytes + c[2].rom_bytes)  # stable: list order


def float64_km_per_kwh(
    table: ValueTable, models: Models, config: Config
) -> dict[str, dict[str, float]]:
    """km/kWh of each table look-ahead policy (DP-I, DP-II) per cycle on the float64 tables
    (paper protocol)."""
    return {
        spec.name: closed_loop_km_per_kwh(spec.name, table, None, models, config)
        for spec in exported_specs(PolicyKind.TABLE_LOOKAHEAD)
    }


def coding_changes(
    table: ValueTable,
    value: TableExport,
    coded_expected: TableExport,
    models: Models,
    config: Config,
    baseline: dict[str, dict[str, float]],
) -> dict[str, dict[str, float]]:
    """km/kWh change, %, of each table look-ahead policy on the coded table it reads (DP-I on
    ``coded_expected``, DP-II on ``value``) per cycle against
    ``baseline`` (:func:`float64_km_per_kwh`)."""
    coded = {ExportTable.VALUE: value, ExportTable.EXPECTED: coded_expected}
    out = {}
    for spec in exported_specs(PolicyKind.TABLE_LOOKAHEAD):
        kind = spec.name
        got = closed_loop_km_per_kwh(kind, table, coded[spec.export.table], models, config)
        out[kind] = {c: 100.0 * (got[c] / baseline[kind][c] - 1.0) for c in got}
    return out


def _name(grid: Sequence[float] | None, export: TableExport) -> str:
    if grid is None:
        return "as solved"
    below, above = export.barrier_cells
    return " x ".join(f"{s:g}" for s in grid) + f", soft barrier {below} + {above} cells"
