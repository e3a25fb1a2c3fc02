"""A sweep of DP solves in sequence and on a local Ray: speed-up and per-task overhead.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep.py [--grid 20x1.5] [--cpus 2] [--json FILE]

The sweep is the DP table of the coarse test config (tests/coarse_config.py) on a
``--grid`` of gap step x speed step and on the same grid with a gap step 1 m longer, each
solved for every non-empty set of the built-in cycles: 14 tasks of several seconds each,
of about the same work, through ``ecoacc_codegen.executor.run_tasks``. numba runs one thread
per task in both passes (``NUMBA_NUM_THREADS=1``, as in a Ray worker, which holds one
core), and the driver solves one table before the clock starts so that the sequential pass
does not pay numba's start. Prints the load average before each pass, the sequential wall
time, the Ray wall time (Ray started before the clock; its workers' start, imports and
numba's start counted), the speed-up, and the overhead per task: Ray's core-seconds
(wall time x cores) beyond the tasks' own, over the number of tasks. Checks that both
passes wrote the same bytes.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ["NUMBA_NUM_THREADS"] = "1"  # before numba loads: one core per task, as on Ray
os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from coarse_config import COARSE  # noqa: E402

from ecoacc_codegen.config import config_from_mapping  # noqa: E402
from ecoacc_codegen.cycles import list_cycles  # noqa: E402
from ecoacc_codegen.executor import WORKER_ENV, ExecutorOptions, run_tasks  # noqa: E402
from ecoacc_codegen.sweep import solve_table_task, table_tasks  # noqa: E402


def sweep_requests(gap_step: float, speed_step: float):
    coarse = config_from_mapping(COARSE)
    cycles = list_cycles()
    sets = [s for n in range(1, len(cycles) + 1) for s in itertools.combinations(cycles, n)]
    requests = []
    for gap in (gap_step, gap_step + 1.0):
        dp = dataclasses.replace(coarse.dp, gap_step_m=gap, speed_step_mps=speed_step)
        requests += [(coarse.replace(dp=dp), s) for s in sets]
    return requests


def load() -> float:
    return os.getloadavg()[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="20x1.5", help="gap step x speed step of the tables")
    parser.add_argument("--cpus", type=int, default=os.cpu_count(), help="the local Ray's cores")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    import ray  # deferred: the benchmark's Ray pass

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        base = config_from_mapping(COARSE)
        solve_table_task(root / "warm", base, ("us06",), "")  # numba compiled or loaded
        gap_step, speed_step = (float(x) for x in args.grid.split("x"))
        tasks = table_tasks(sweep_requests(gap_step, speed_step), root / "serial", sub="")
        n = len(tasks)
        grids = f"{gap_step:g} and {gap_step + 1:g} m x {speed_step:g} m/s"
        print(f"{n} tasks: DP solves on {grids}, one core each")

        load_serial = load()
        start = time.perf_counter()
        serial = run_tasks(tasks, root / "serial", progress=False)
        serial_s = time.perf_counter() - start
        serial_work = sum(o.seconds for o in serial.outputs.values())

        started = time.perf_counter()
        ray.init(
            num_cpus=args.cpus,
            include_dashboard=False,
            runtime_env={"env_vars": WORKER_ENV},
            log_to_driver=False,
        )
        ray_start_s = time.perf_counter() - started
        load_ray = load()
        start = time.perf_counter()
        on_ray = run_tasks(tasks, root / "ray", ExecutorOptions("ray"), progress=False)
        ray_s = time.perf_counter() - start
        ray.shutdown()
        ray_work = sum(o.seconds for o in on_ray.outputs.values())
        assert not serial.failed and not on_ray.failed, (serial.failed, on_ray.failed)
        same = all(
            (root / "serial" / f"{t.key}.npz").read_bytes()
            == (root / "ray" / f"{t.key}.npz").read_bytes()
            for t in tasks
        )
    figures = {
        "tasks": n,
        "grid": args.grid,
        "cpus": args.cpus,
        "load_before_serial": load_serial,
        "load_before_ray": load_ray,
        "serial_s": serial_s,
        "serial_task_s": serial_work,
        "ray_init_s": ray_start_s,
        "ray_s": ray_s,
        "ray_task_s": ray_work,
        "speedup": serial_s / ray_s,
        "overhead_per_task_s": (ray_s * args.cpus - ray_work) / n,
        "identical_tables": same,
        "serial_task_seconds": {k: o.seconds for k, o in serial.outputs.items()},
        "ray_task_seconds": {k: o.seconds for k, o in on_ray.outputs.items()},
    }
    print(f"load average (1 min) before: sequential {load_serial:.2f}, Ray {load_ray:.2f}")
    print(f"sequential: {serial_s:.1f} s ({serial_work:.1f} s in the tasks)")
    print(
        f"local Ray on {args.cpus} cores: {ray_s:.1f} s ({ray_work:.1f} s in the tasks; "
        f"ray.init {ray_start_s:.1f} s before the clock)"
    )
    print(
        f"speed-up {figures['speedup']:.2f}x; overhead per task "
        f"{figures['overhead_per_task_s']:.2f} s (core-seconds beyond the tasks' own / tasks)"
    )
    print(f"same table bytes in both passes: {same}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
