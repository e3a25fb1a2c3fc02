"""A sweep on a simulated two-node Ray cluster on this machine (``ray.cluster_utils``).

The head node has no CPU, so every task runs on the second node, in a temporary folder
under that node's own temporary directory; the artifacts folder is the driver's alone:
the tasks never see its path, their inputs (a DP table) travel as bytes and their
artefacts come back as bytes.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
from coarse_config import COARSE

from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.executor import WORKER_ENV, ExecutorOptions, run_tasks
from ecoacc_codegen.sweep import EvalJob, evaluate_jobs, folders, table_tasks


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    pytest.importorskip("ray")
    import ray
    from ray.cluster_utils import Cluster

    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    worker_tmp = tmp_path_factory.mktemp("worker-node-tmp")
    head = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 0, "include_dashboard": False},
    )
    head.add_node(num_cpus=2)
    ray.init(
        address=head.address,
        runtime_env={"env_vars": {**WORKER_ENV, "TMPDIR": str(worker_tmp)}},
        log_to_driver=False,
    )
    yield ExecutorOptions("ray", address=head.address), worker_tmp
    ray.shutdown()
    head.shutdown()


@pytest.mark.slow
def test_a_sweep_on_two_nodes_writes_only_into_the_drivers_folder(tmp_path, cluster):
    options, worker_tmp = cluster
    import ray

    assert len([n for n in ray.nodes() if n["Alive"]]) == 2
    artifacts = tmp_path / "driver-artifacts"
    config = config_from_mapping(COARSE)
    sets = [("hwfet", "us06"), ("hwfet", "wltc3b")]
    tasks = table_tasks([(config, s) for s in sets], folders(artifacts)["dp"])
    for task in tasks:
        assert str(artifacts) not in repr(task.args), "a task is not told the driver's folder"
    outcome = run_tasks(tasks, folders(artifacts), options, progress=False)
    print({k: round(o.seconds, 1) for k, o in outcome.outputs.items()})
    assert not outcome.failed
    for output in outcome.outputs.values():
        assert output.pid != os.getpid()
        assert Path(output.folder).parent == worker_tmp, "ran in the worker node's temp dir"
    assert sorted(p.name for p in (artifacts / "dp").glob("*.npz")) == sorted(
        f"{t.key}.npz" for t in tasks
    )
    assert not list(worker_tmp.glob("ecoacc-task-*")), "the tasks' folders are removed"
    # an evaluation on the second node gets the driver's table as bytes: it solves nothing
    config_loo = config.replace(dp=dataclasses.replace(config.dp, training="leave-one-out"))
    job = EvalJob("us06", config_loo, ("dp1",), load_cycle("us06"), "paper", with_oracle=False)
    evaluations, outcome = evaluate_jobs([job], artifacts, options, progress=False)
    assert not outcome.failed and outcome.written == [], "the table came with the task"
    (row,) = evaluations["us06"].rows
    assert row["policy"] == "dp1" and row["collisions"] == 0
    here, _ = evaluate_jobs([job], artifacts, progress=False)
    assert here["us06"].rows == [row], "the same row as in sequence on the driver"
