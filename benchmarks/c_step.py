"""Cost of every exported step function and network: instructions per call, ROM, RAM, stack.

    .venv/bin/python benchmarks/c_step.py [--generated generated] [--json FILE]

Builds generated/ with gcc -O2 -ffp-contract=off (the export's flags) and measures, with
``ecoacc_codegen.verify.footprint``, every step function over the golden input vectors
(tests/golden/: a closed-loop stretch, random states, bad inputs) and every network over
its golden inputs: instructions per call (callgrind, one dump per call: max and mean),
ROM (text + rodata of the objects it links), RAM (static data + the caller's state) and
the worst-case stack (gcc -fcallgraph-info). For the networks it also prints instructions
per multiply-accumulate against the plain sequential-sum reference loop, built and counted
in the same run (benchmarks/c_inference.py), and checks both agree bit for bit.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from c_inference import CALLS, build, inclusive_instructions, synthetic_actor  # noqa: E402

from ecoacc_codegen.config import Config  # noqa: E402
from ecoacc_codegen.export.onnx_c import load_network  # noqa: E402
from ecoacc_codegen.verify.footprint import footprint_report, format_footprint  # noqa: E402
from ecoacc_codegen.verify.golden import find_onnx  # noqa: E402

GOLDEN = ROOT / "tests" / "golden"
TARGETS = {"step_instructions_max": 2e6, "dp1_instructions_max": 50e3, "stack_bytes": 4096}


def golden_rows(name: str) -> list[list[float]]:
    data = json.loads((GOLDEN / f"{name}.json").read_text())
    return [[float(v) for v in row] for row in data["inputs"]]


def network_ratios(manifest: dict) -> list[tuple[str, int, float, float]]:
    """(network, MACs, generated instr/MAC, reference instr/MAC) with a bit-identity check."""
    import subprocess

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        # the reference shape (DDPG actor 3 -> 256 -> 256 -> 2), then the shipped ones
        models = [("actor_3x256x256x2", synthetic_actor(Path(tmp) / "actor.onnx"))]
        for name, comp in sorted(manifest["components"].items()):
            if name.startswith("net_"):
                models.append((name, find_onnx(comp["source"], Config(), ROOT / "artifacts")))
        for name, path in models:
            net = load_network(path, name.removeprefix("net_"))
            folder = Path(tmp) / name
            folder.mkdir()
            exe, gen, ref = build(folder, net, path, "-O2")
            mismatches = int(
                subprocess.run(
                    [str(exe), "50", "0"], capture_output=True, text=True, check=True
                ).stdout
            )
            if mismatches:
                raise SystemExit(f"{name}: generated and reference loop disagree")
            g = inclusive_instructions(exe, 1, gen, CALLS) / net.macs
            r = inclusive_instructions(exe, 2, ref, CALLS) / net.macs
            rows.append((name, net.macs, g, r))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generated", default=str(ROOT / "generated"))
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    generated = Path(args.generated)
    manifest = json.loads((generated / "manifest.json").read_text())
    networks = {
        name: golden_rows(name)
        for name in manifest["components"]
        if name.startswith("net_") and (GOLDEN / f"{name}.json").is_file()
    }
    footprints, data = footprint_report(generated, golden_rows("dp1"), networks)
    print("gcc -O2 -ffp-contract=off, x86-64; callgrind, one count per call")
    print(format_footprint(footprints))
    print()
    print("| entry | ROM x86-64 / PPC750 [B] | worst stack x86-64 / PPC750 [B] |")
    print("| --- | ---: | ---: |")
    for fp in footprints:
        ppc = data[fp.name].get("ppc750", {})
        rom, stack = (f"{ppc[k]:,}" if k in ppc else "-" for k in ("rom_bytes", "stack_bytes"))
        print(f"| `{fp.entry}` | {fp.rom_bytes:,} / {rom} | {fp.stack_bytes:,} / {stack} |")
    print()
    print("| network | MACs | generated instr./MAC | plain loop instr./MAC | ratio |")
    print("| --- | ---: | ---: | ---: | ---: |")
    ratios = network_ratios(manifest)
    for name, macs, g, r in ratios:
        print(f"| `{name}` | {macs} | {g:.3f} | {r:.3f} | {g / r:.2f} |")
    print()
    print("targets: every step <= 2e6 instructions, DP-I <= 50e3, stack <= 4 KiB")
    for fp in footprints:
        if fp.entry.endswith("_step"):
            limit = TARGETS["dp1_instructions_max"] if fp.name == "dp1" else 2e6
            verdict = (
                "ok" if fp.instructions_max <= limit else f"{fp.instructions_max / limit:.1f}x over"
            )
            print(
                f"  {fp.name}: {fp.instructions_max:,} instructions ({verdict}), "
                f"stack {fp.stack_bytes} B ({'ok' if fp.stack_bytes <= 4096 else 'over'})"
            )
    if args.json:
        for name, macs, g, r in ratios:
            entry = data.setdefault(name, {"macs": macs})
            entry.update(instructions_per_mac=g, reference_instructions_per_mac=r)
        Path(args.json).write_text(json.dumps(data, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
