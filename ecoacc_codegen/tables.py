"""Result tables as aligned terminal text and as Markdown."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Column:
    key: str
    header: str
    fmt: str = ""  # format spec for numbers, e.g. ".1f"

    def cell(self, row: dict[str, Any]) -> str:
        value = row.get(self.key)
        if value is None:
            return "-"
        if isinstance(value, bool):
            return "yes" if value else "no"
        return format(value, self.fmt) if isinstance(value, int | float) else str(value)


EVALUATION_COLUMNS = (
    Column("policy", "policy"),
    Column("cycle", "cycle"),
    Column("protocol", "protocol"),
    Column("distance_m", "distance [m]", ".1f"),
    Column("energy_kWh", "energy [kWh]", ".4f"),
    Column("model_energy_kWh", "model [kWh]", ".4f"),
    Column("km_per_kWh", "km/kWh", ".4f"),
    Column("ratio_vs_front_pct", "ratio [%]", ".1f"),
    Column("oracle_gain_share", "oracle share", ".2f"),
    Column("min_gap_m", "min gap [m]", ".1f"),
    Column("max_gap_m", "max gap [m]", ".1f"),
    Column("min_time_gap_s", "min time gap [s]", ".2f"),
    Column("collisions", "collisions", "d"),
    Column("gap_violations", "gap > max", "d"),  # steps beyond constraints.gap_max_m
    Column("margin_violations", "gap < min", "d"),  # steps at or inside d0 + t_h v
    Column("limit_violations", "limited", "d"),
    Column("trip_completed", "trip done"),
)


def text_table(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> str:
    """Columns aligned with spaces: text left, numbers right."""
    cells = [[c.cell(r) for c in columns] for r in rows]
    widths = [
        max(len(c.header), *(len(row[i]) for row in cells)) if cells else len(c.header)
        for i, c in enumerate(columns)
    ]
    numeric = [bool(c.fmt) for c in columns]

    def line(values: Sequence[str]) -> str:
        return "  ".join(
            v.rjust(w) if n else v.ljust(w) for v, w, n in zip(values, widths, numeric, strict=True)
        ).rstrip()

    header = line([c.header for c in columns])
    return "\n".join([header, "-" * len(header), *(line(row) for row in cells)])


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[Column]) -> str:
    """A GitHub-flavoured Markdown table."""
    align = ["---:" if c.fmt else ":---" for c in columns]
    lines = ["| " + " | ".join(c.header for c in columns) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(c.cell(r) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
