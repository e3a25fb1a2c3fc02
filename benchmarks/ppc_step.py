"""Instructions per call on the PowerPC 750 against x86-64, every exported step and network.

    .venv/bin/python benchmarks/ppc_step.py [--generated generated] [--vectors 12] [--json FILE]

Builds the export twice with its own flags at -O2: for x86-64, counted with callgrind (as
``benchmarks/c_step.py`` does), and for the PowerPC 750 of the MicroAutoBox II class
(``powerpc-linux-gnu-gcc -mcpu=750``, static), counted under qemu-ppc with every executed
instruction logged (``ecoacc_codegen.verify.footprint.ppc750_instructions``). Both run the
same ``--vectors`` golden input vectors (evenly spaced over tests/golden: the closed-loop
stretch, random states and bad inputs), so the ratio PowerPC / x86-64 is per vector. Prints
per entry the max and mean on each target, the ratio of the means, and the PowerPC time of
the worst call at 900 MHz and one instruction per cycle. x86-64 runs the networks on SSE
vectors; the PowerPC 750 has no vector unit, which is what the ratio shows. With 12 vectors
about 5 minutes on 2 cores, most of it ADP's trace (some 3.4 million instructions a step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "benchmarks"))

from c_step import GOLDEN, golden_rows  # noqa: E402

from ecoacc_codegen.verify.footprint import (  # noqa: E402
    measure_footprint,
    ppc750_instructions,
    ppc750_microseconds,
)


def sample(rows: list[list[float]], n: int) -> list[list[float]]:
    """``n`` rows evenly spaced over ``rows``, the first and the last included."""
    if n >= len(rows):
        return rows
    return [rows[i] for i in np.linspace(0, len(rows) - 1, n).round().astype(int)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generated", default=str(ROOT / "generated"))
    parser.add_argument("--vectors", type=int, default=12, help="golden vectors per entry")
    parser.add_argument("--json", metavar="FILE", help="also write the counts as JSON")
    args = parser.parse_args()
    if args.vectors < 1:
        parser.error("--vectors must be at least 1")
    generated = Path(args.generated)
    manifest = json.loads((generated / "manifest.json").read_text())
    steps = sample(golden_rows("dp1"), args.vectors)
    networks = {
        name: sample(golden_rows(name), args.vectors)
        for name in manifest["components"]
        if name.startswith("net_") and (GOLDEN / f"{name}.json").is_file()
    }
    host = {fp.name: fp for fp in measure_footprint(generated, steps, networks)}
    ppc = ppc750_instructions(generated, steps, networks)
    print(f"gcc -O2 -ffp-contract=off; {args.vectors} golden vectors per entry")
    print("| entry | x86-64 max / mean | PowerPC 750 max / mean | ratio | PPC750 @ 900 MHz |")
    print("| --- | ---: | ---: | ---: | ---: |")
    out = {}
    for name, fp in host.items():
        counts = ppc.get(name, [])
        if not counts or not fp.instructions:
            continue
        ratio = float(np.mean(counts)) / fp.instructions_mean
        worst_us = ppc750_microseconds(max(counts))
        print(
            f"| `{fp.entry}` | {fp.instructions_max:,} / {fp.instructions_mean:,.0f} | "
            f"{max(counts):,} / {np.mean(counts):,.0f} | {ratio:.2f} | {worst_us:,.0f} us |"
        )
        out[name] = {"x86_64": fp.instructions, "ppc750": counts, "ratio_of_means": ratio}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
