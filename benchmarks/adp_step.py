"""The Python ADP-Forward controller's cost per control step: compiled against numpy.

    .venv/bin/python benchmarks/adp_step.py [--cycle us06] [--json FILE]

Drives the shipped value network's controller (``AdpForwardPolicy``, default car) through
``ecoacc evaluate``'s simulator on one cycle twice in one run: with the compiled look-ahead
(``ecoacc_codegen.adp.kernel``, numba, compiled before the clock starts) and with the numpy
reference path (``AdpForwardPolicy.numpy_sequence_cost``). Prints each run's wall time,
milliseconds per control step, the speed-up, and whether both drove the same trip
(km/kWh and every command equal).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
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
from ecoacc_codegen.simulation.simulator import simulate  # noqa: E402


def drive(policy: AdpForwardPolicy, cycle, models, config) -> tuple[float, object]:
    start = time.perf_counter()
    result = simulate(policy, cycle, models, config)
    return time.perf_counter() - start, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycle", default="us06", help="built-in cycle (default: %(default)s)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    config = Config()
    models = build_models(config)
    cycle = load_cycle(args.cycle)
    path = shipped_adp_model(config, models)
    value_fn = OnnxValueFunction(path)
    compiled = AdpForwardPolicy(value_fn, models, config)
    reference = AdpForwardPolicy(value_fn, models, config, compiled=False)
    compiled.optimise(300.0, 18.0, np.array([20.0, 20.5, 21.0]))  # numba: load or compile
    runs = {}
    for name, policy in (("compiled", compiled), ("numpy", reference)):
        seconds, result = drive(policy, cycle, models, config)
        runs[name] = (seconds, result)
        steps = len(result.trajectory["time_s"]) - 1
        print(f"{name:9s} {seconds:7.2f} s  {1e3 * seconds / steps:6.2f} ms/step  ({steps} steps)")
    (fast, a), (slow, b) = runs["compiled"], runs["numpy"]
    same = a.metrics["km_per_kWh"] == b.metrics["km_per_kWh"] and all(
        np.array_equal(a.trajectory[key], b.trajectory[key]) for key in a.trajectory
    )
    print(f"speed-up {slow / fast:.1f}x; same trip (every command, km/kWh): {same}")
    if args.json:
        figures = {
            "cycle": args.cycle,
            "compiled_s": fast,
            "numpy_s": slow,
            "speedup": slow / fast,
            "same_trip": same,
        }
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
