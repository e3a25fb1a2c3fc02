"""Result tables as aligned terminal text and as Markdown."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .paper import PAPER_RATIOS_PCT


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


def headline_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: one row per policy, ratio % (oracle share) per cycle and protocol."""
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    protocols = list(dict.fromkeys(r["protocol"] for r in rows))
    cycles = list(dict.fromkeys(r["cycle"] for r in rows))
    columns = [(p, c) for p in protocols for c in cycles]
    index = {(r["policy"], r["protocol"], r["cycle"]): r for r in rows}

    def cell(row: dict[str, Any] | None) -> str:
        if row is None or row.get("ratio_vs_front_pct") is None:
            return "-"
        share = row.get("oracle_gain_share")
        text = f"{row['ratio_vs_front_pct']:.1f}" + (f" ({share:.2f})" if share is not None else "")
        return text + (" incomplete" if row.get("trip_completed") is False else "")

    header = "| policy | " + " | ".join(f"{c} ({p})" for p, c in columns) + " |"
    lines = [header, "| :--- |" + " ---: |" * len(columns)]
    for policy in policies:
        cells = [cell(index.get((policy, p, c))) for p, c in columns]
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
        if policy in PAPER_RATIOS_PCT:
            paper = PAPER_RATIOS_PCT[policy]
            ref = [f"{paper[c]:.1f}" if p == "paper" and c in paper else "" for p, c in columns]
            lines.append(f"| *{policy}, paper (CarMaker)* | " + " | ".join(ref) + " |")
    return "\n".join(lines)
