"""ADP's closed-loop floor: the shipped value network with its weights nudged by a relative amount.

    .venv/bin/python benchmarks/adp_weight_noise.py [--relative 1e-7 | --one-entry] [--seeds 5]
                                                    [--cycles hwfet,us06,wltc3b] [--json FILE]

Drives ADP-Forward (``AdpForwardPolicy``, the compiled look-ahead ``ecoacc evaluate`` uses)
on the shipped value network of the default car, on each cycle under the paper and trip
protocols: once as shipped, then once per seed with every weight and bias multiplied by
``1 + relative * u`` (``u`` uniform in [-1, 1]) and rounded back to float32. At
``--relative 1e-7`` that moves about half of them by one unit in the last place and leaves
the rest as they are: a change smaller than any refit of the network makes. ``--one-entry``
moves a single weight or bias per seed, drawn at random, up by one unit in the last place
instead. Prints the ratio to the front vehicle per cycle and protocol, its change per seed,
the largest change and the collisions and gap violations; the ADP floor study of
docs/experiments.md was measured with it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecoacc_codegen.adp.artifact import shipped_adp_model  # noqa: E402
from ecoacc_codegen.adp.controller import AdpForwardPolicy  # noqa: E402
from ecoacc_codegen.adp.onnx_model import OnnxValueFunction  # noqa: E402
from ecoacc_codegen.config import Config  # noqa: E402
from ecoacc_codegen.cycles import load_cycle  # noqa: E402
from ecoacc_codegen.model import build_models  # noqa: E402
from ecoacc_codegen.simulation.metrics import ratio_vs_front_pct  # noqa: E402
from ecoacc_codegen.simulation.simulator import simulate, simulate_front  # noqa: E402

PROTOCOLS = ("paper", "trip")


def nudged(value_fn: OnnxValueFunction, relative: float, seed: int) -> tuple[int, int]:
    """Multiply ``value_fn``'s Gemm weights and biases by ``1 + relative * u`` in place
    (float32 again); returns (entries changed, entries)."""
    rng = np.random.default_rng(seed)
    layers, changed, total = [], 0, 0
    for op, params in value_fn.layers:
        if op == "Gemm":
            new = []
            for array in params:
                factor = 1.0 + relative * rng.uniform(-1.0, 1.0, array.shape)
                moved = (array.astype(np.float64) * factor).astype(np.float32)
                changed += int(np.count_nonzero(moved != array))
                total += array.size
                new.append(moved)
            params = tuple(new)
        layers.append((op, params))
    value_fn.layers = layers
    return changed, total


def nudged_one(value_fn: OnnxValueFunction, seed: int) -> str:
    """Move one Gemm entry of ``value_fn``, drawn at random, up by one float32 unit in the
    last place, in place; returns which (layer, weight or bias, index)."""
    rng = np.random.default_rng(seed)
    entries = [
        (i, kind, index)
        for i, (op, params) in enumerate(value_fn.layers)
        if op == "Gemm"
        for kind, array in zip(("weight", "bias"), params, strict=True)
        for index in np.ndindex(array.shape)
    ]
    i, kind, index = entries[int(rng.integers(len(entries)))]
    arrays = [a.copy() for a in value_fn.layers[i][1]]
    array = arrays[0 if kind == "weight" else 1]
    array[index] = np.nextafter(array[index], np.float32(np.inf))
    value_fn.layers[i] = ("Gemm", tuple(arrays))
    gemm = sum(op == "Gemm" for op, _ in value_fn.layers[:i])
    return f"gemm {gemm} {kind} {tuple(int(k) for k in index)}"


def drive(value_fn: OnnxValueFunction, cycles, fronts, models, config) -> dict:
    """{(cycle, protocol): (ratio %, collisions, gap violations)} of ADP on this network."""
    out = {}
    for cycle in cycles:
        for protocol in PROTOCOLS:
            policy = AdpForwardPolicy(value_fn, models, config)
            run = simulate(policy, cycle, models, config, protocol)
            front = fronts[(cycle.name, protocol)]
            ratio = ratio_vs_front_pct(run.metrics, front.metrics)
            out[(cycle.name, protocol)] = (
                ratio,
                int(run.metrics["collisions"]),
                int(run.metrics["gap_violations"]),
            )
    return out


def _violation_count(runs: dict) -> int:
    return sum(collisions + gap for _, collisions, gap in runs.values())


def _violations(runs: dict) -> str:
    count = _violation_count(runs)
    return f"  {count} collisions or gap violations" if count else ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--relative", type=float, default=1e-7, help="(default: %(default)g)")
    parser.add_argument(
        "--one-entry", action="store_true", help="move one entry by one ulp per seed instead"
    )
    parser.add_argument("--seeds", type=int, default=5, help="nudged networks (default: 5)")
    parser.add_argument("--cycles", default="hwfet,us06,wltc3b", help="(default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    config = Config()
    models = build_models(config)
    cycles = [load_cycle(name) for name in args.cycles.split(",")]
    fronts = {(c.name, p): simulate_front(c, models, config, p) for c in cycles for p in PROTOCOLS}
    path = shipped_adp_model(config, models)
    shipped = drive(OnnxValueFunction(path), cycles, fronts, models, config)
    keys = list(shipped)
    labels = [f"{c}/{p}" for c, p in keys]  # the JSON's row names
    print(f"network: {path.name}; change of the ratio to the front vehicle, points")
    print(f"{'':34s}" + "".join(f"{c[:7]:>9s} {p[0]}" for c, p in keys) + "   largest")
    print(
        f"{'shipped (ratio, %)':34s}"
        + "".join(f"{shipped[k][0]:11.3f}" for k in keys)
        + _violations(shipped)
    )
    rows = []
    for seed in range(1, args.seeds + 1):
        value_fn = OnnxValueFunction(path)
        if args.one_entry:
            what = nudged_one(value_fn, seed)
        else:
            changed, total = nudged(value_fn, args.relative, seed)
            what = f"{changed}/{total} moved"
        runs = drive(value_fn, cycles, fronts, models, config)
        deltas = [runs[k][0] - shipped[k][0] for k in keys]
        largest = max(abs(d) for d in deltas)
        label = f"seed {seed} ({what})"
        print(
            f"{label:34s}"
            + "".join(f"{d:+11.3f}" for d in deltas)
            + f"  {largest:8.3f}"
            + _violations(runs)
        )
        rows.append(
            {"seed": seed, "nudged": what, "largest_points": largest,
             "changes_points": dict(zip(labels, deltas, strict=True)),
             "collisions_and_gap_violations": _violation_count(runs)}
        )  # fmt: skip
    if rows:
        largest = max(r["largest_points"] for r in rows)
        print(f"largest change over {len(rows)} seeds: {largest:.3f}")
    if args.json:
        figures = {
            "network": path.name,
            "nudge": "one entry by one ulp" if args.one_entry else f"relative {args.relative:g}",
            "shipped_ratio_pct": {n: shipped[k][0] for n, k in zip(labels, keys, strict=True)},
            "seeds": rows,
        }
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
