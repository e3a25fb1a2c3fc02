"""What a compressed table costs in closed loop: the DP-Forward policy that reads it, on the
three cycles, float64 table against the exported one."""

from __future__ import annotations

from typing import Any

from ..config import Config
from ..cycles import load_cycle
from ..dp.policies import FORWARD_POLICIES
from ..dp.table import ValueTable
from ..model import Models
from ..simulation.simulator import simulate
from .lut import TableExport

CYCLES = ("hwfet", "us06", "wltc3b")


def table_closed_loop_change(
    kind: str, table: ValueTable, export: TableExport, models: Models, config: Config
) -> dict[str, dict[str, Any]]:
    """Per cycle (paper protocol): km/kWh of ``kind`` (dp1: ``export`` is its expected
    cost-to-go table; dp2: the value table) with the float64 table and with the exported one."""
    cls = FORWARD_POLICIES[kind]
    out = {}
    for name in CYCLES:
        cycle = load_cycle(name)
        base = _km_per_kwh(cls(table, models, config), cycle, models, config)
        exported = export.attach(cls(table, models, config))
        got = _km_per_kwh(exported, cycle, models, config)
        out[name] = {
            "float64_km_per_kWh": base,
            "exported_km_per_kWh": got,
            "change_pct": 100.0 * (got / base - 1.0),
        }
    return out


def _km_per_kwh(policy, cycle, models: Models, config: Config) -> float:
    return float(simulate(policy, cycle, models, config, "paper").metrics["km_per_kWh"])
