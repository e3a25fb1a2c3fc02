"""What a compressed table costs in closed loop: the DP-Forward policy that reads it, on the
three cycles, float64 table against the exported one."""

from __future__ import annotations

from typing import Any

from ..config import Config
from ..cycles import load_cycle
from ..dp.policies import FORWARD_POLICIES
from ..dp.table import ValueTable
from ..export.lut import TableExport
from ..model import Models
from ..simulation.simulator import simulate

CYCLES = ("hwfet", "us06", "wltc3b")


def table_closed_loop_change(
    kind: str, table: ValueTable, export: TableExport, models: Models, config: Config
) -> dict[str, dict[str, Any]]:
    """Per cycle (paper protocol): km/kWh of ``kind`` (dp1: ``export`` is its expected
    cost-to-go table; dp2: the value table) with the float64 table and with the exported one."""
    base = closed_loop_km_per_kwh(kind, table, None, models, config)
    got = closed_loop_km_per_kwh(kind, table, export, models, config)
    return {
        name: {
            "float64_km_per_kWh": base[name],
            "exported_km_per_kWh": got[name],
            "change_pct": 100.0 * (got[name] / base[name] - 1.0),
        }
        for name in CYCLES
    }


def closed_loop_km_per_kwh(
    kind: str, table: ValueTable, export: TableExport | None, models: Models, config: Config
) -> dict[str, float]:
    """km/kWh of the DP-Forward policy ``kind`` per cycle (paper protocol), reading
    ``export`` instead of its float64 table when one is given."""
    cls = FORWARD_POLICIES[kind]
    out = {}
    for name in CYCLES:
        policy = cls(table, models, config)
        if export is not None:
            policy = export.attach(policy)
        run = simulate(policy, load_cycle(name), models, config, "paper")
        out[name] = float(run.metrics["km_per_kWh"])
    return out
