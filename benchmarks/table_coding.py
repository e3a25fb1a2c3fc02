"""What a table coding costs in closed loop: DP-I and DP-II on the coded tables, per soft barrier.

    .venv/bin/python benchmarks/table_coding.py [--config FILE | builtin:NAME]
                                                [--grid 70,1,2] [--cells 3,8 3,7 2,10]
                                                [--storage uint16] [--noise-J A --seeds N]
                                                [--artifacts DIR] [--json FILE]

The value table of the config (found in ``--artifacts``/dp or solved there first) and DP-I's
expected cost-to-go, each coded as ``ecoacc-export`` codes them (``uint16``, split layout on
``--grid``; ``--storage float64`` keeps the coarse values unquantised) with each soft-barrier
width of ``--cells`` (cells below, above; ``export.lut.continued_columns``), driven by DP-I
and DP-II on HWFET, US06 and WLTC 3b (paper protocol) against the float64 tables, as the
exporter measures its candidates. Prints the km/kWh change per policy and cycle and the
largest, per width, with the ROM per table; the table coding study of docs/experiments.md
was measured with it.

``--noise-J A`` measures the closed loop's own floor instead of a coding: the float64
tables as solved with uniform noise in [-A, A] J added to every feasible entry, one row per
seed of ``--seeds``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecoacc_codegen.config import load_config  # noqa: E402
from ecoacc_codegen.dp.expected import expected_value_table  # noqa: E402
from ecoacc_codegen.dp.moves import INFEASIBLE_THRESHOLD_J  # noqa: E402
from ecoacc_codegen.dp.table import ensure_value_table, training_cycles  # noqa: E402
from ecoacc_codegen.export.lut import (  # noqa: E402
    DEFAULT_BARRIER_CELLS,
    STORAGE_TYPES,
    TableExport,
    build_table_export,
)
from ecoacc_codegen.model import build_models  # noqa: E402
from ecoacc_codegen.verify.coding import coding_changes, float64_km_per_kwh  # noqa: E402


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
    parser.add_argument(
        "--noise-J", type=float, help="the float64 tables plus uniform noise of this amplitude"
    )
    parser.add_argument("--seeds", type=int, default=5, help="noise seeds (default: 5)")
    parser.add_argument("--artifacts", type=Path, default=ROOT / "artifacts")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    models = build_models(config)
    table = ensure_value_table(config, models, training_cycles(config), args.artifacts / "dp")
    expected = expected_value_table(table, config)
    base = float64_km_per_kwh(table, models, config)
    if args.noise_J is None:
        codings = {
            f"{cells[0]} + {cells[1]} cells": (
                build_table_export(table, args.storage, args.grid, cells),
                build_table_export(expected, args.storage, args.grid, cells),
            )
            for cells in args.cells
        }
    else:
        exact = build_table_export(table, "float64"), build_table_export(expected, "float64")
        codings = {
            f"noise +-{args.noise_J:g} J, seed {seed}": _noisy(exact, args.noise_J, seed)
            for seed in range(args.seeds)
        }
    rows = []
    for name, (value, coded_expected) in codings.items():
        change = coding_changes(table, value, coded_expected, models, config, base)
        largest = max(abs(x) for per_cycle in change.values() for x in per_cycle.values())
        rom = max(value.rom_bytes, coded_expected.rom_bytes)
        rows.append(
            {"coding": name, "rom_bytes": rom, "change_pct": change, "largest_pct": largest}
        )
        cycles = " / ".join(f"{x:+.3f}" for k in ("dp1", "dp2") for x in change[k].values())
        print(
            f"{name}, {rom} bytes per table: largest {largest:.3f} %  (dp1, dp2: {cycles} %)",
            flush=True,
        )
    if args.json:
        if args.noise_J is None:
            figures = {"grid": list(args.grid), "storage": args.storage, "rows": rows}
        else:
            figures = {"noise_J": args.noise_J, "rows": rows}
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


def _noisy(exports: tuple[TableExport, ...], amplitude_J: float, seed: int) -> tuple:
    """The float64 exports with uniform noise on every feasible entry."""
    rng = np.random.default_rng(seed)
    out = []
    for export in exports:
        noise = rng.uniform(-amplitude_J, amplitude_J, export.codes.shape)
        feasible = export.codes < INFEASIBLE_THRESHOLD_J
        out.append(replace(export, codes=np.where(feasible, export.codes + noise, export.codes)))
    return tuple(out)


if __name__ == "__main__":
    sys.exit(main())
