"""What a table coding costs in closed loop: DP-I and DP-II on the coded tables, per soft barrier.

    .venv/bin/python benchmarks/table_coding.py [--config FILE | builtin:NAME]
                                                [--grid 70,1,2] [--cells 3,8 3,7 2,10]
                                                [--storage uint16] [--artifacts DIR]
                                                [--json FILE]

The value table of the config (found in ``--artifacts``/dp or solved there first) and DP-I's
expected cost-to-go, each coded as ``ecoacc-export`` codes them (``uint16``, split layout on
``--grid``; ``--storage float64`` keeps the coarse values unquantised) with each soft-barrier
width of ``--cells`` (cells below, above; ``export.lut.continued_columns``), driven by DP-I
and DP-II on HWFET, US06 and WLTC 3b (paper protocol) against the float64 tables, as the
exporter measures its candidates. Prints the km/kWh change per policy and cycle and the
largest, per width; the table coding study of docs/experiments.md was measured with it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecoacc_codegen.config import load_config  # noqa: E402
from ecoacc_codegen.dp.expected import expected_value_table  # noqa: E402
from ecoacc_codegen.dp.table import ensure_value_table, training_cycles  # noqa: E402
from ecoacc_codegen.export.coding import coding_changes, float64_km_per_kwh  # noqa: E402
from ecoacc_codegen.export.lut import (  # noqa: E402
    DEFAULT_BARRIER_CELLS,
    STORAGE_TYPES,
    build_table_export,
)
from ecoacc_codegen.model import build_models  # noqa: E402


def _pair(text: str, kind=float) -> tuple:
    return tuple(kind(x) for x in text.split(","))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", help="TOML config or builtin:NAME (default: built-in)")
    parser.add_argument("--grid", type=_pair, default=(70.0, 1.0, 2.0), help="gap,speed,front")
    parser.add_argument(
        "--cells",
        nargs="+",
        type=lambda s: _pair(s, int),
        default=[DEFAULT_BARRIER_CELLS],
        help="soft-barrier widths BELOW,ABOVE (default: %(default)s)",
    )
    parser.add_argument(
        "--storage", choices=sorted(STORAGE_TYPES), default="uint16", help="(default: uint16)"
    )
    parser.add_argument("--artifacts", type=Path, default=ROOT / "artifacts")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    models = build_models(config)
    table = ensure_value_table(config, models, training_cycles(config), args.artifacts / "dp")
    expected = expected_value_table(table, config)
    base = float64_km_per_kwh(table, models, config)
    rows = []
    for cells in args.cells:
        value = build_table_export(table, args.storage, args.grid, cells)
        coded_expected = build_table_export(expected, args.storage, args.grid, cells)
        change = coding_changes(table, value, coded_expected, models, config, base)
        largest = max(abs(x) for per_cycle in change.values() for x in per_cycle.values())
        rows.append({"barrier_cells": list(cells), "change_pct": change, "largest_pct": largest})
        cycles = " / ".join(f"{x:+.3f}" for k in ("dp1", "dp2") for x in change[k].values())
        print(f"{cells[0]} + {cells[1]} cells: largest {largest:.3f} %  (dp1, dp2: {cycles} %)")
    if args.json:
        figures = {"grid": list(args.grid), "storage": args.storage, "rows": rows}
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
