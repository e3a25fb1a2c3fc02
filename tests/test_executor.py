"""The executor: the same artefacts in sequence here and as Ray tasks; failures; key reuse.

The Ray tests share one local Ray (2 CPUs) per module. DP tables are deterministic: the
same bytes whichever executor solved them (their JSON differs only in the solve's timing).
RL training is seeded and single-threaded (``[rl] torch_threads = 1``): the same ONNX bytes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from coarse_config import COARSE, TINY_ADP
from test_rl import TINY_RL, _toml

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import config_from_mapping, config_to_toml
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.executor import (
    WORKER_ENV,
    ExecutorOptions,
    Task,
    destination,
    run_task,
    run_tasks,
)
from ecoacc_codegen.sweep import (
    EvalJob,
    evaluation_needs,
    folders,
    solve_table_task,
    table_tasks,
)

#: the JSON keys of a table that time its solve (the rest is the same for the same inputs)
TIMING_KEYS = ("seconds", "evaluations_per_second")


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        runtime_env={"env_vars": WORKER_ENV},
        log_to_driver=False,
    )
    yield ExecutorOptions("ray")
    ray.shutdown()


def _table_json(path: Path) -> dict:
    data = json.loads(path.read_text())
    for key in TIMING_KEYS:
        data["convergence"].pop(key)
    return data


def _solve(tmp_path: Path, out: str, *extra: str) -> int:
    config = tmp_path / "coarse.toml"
    config.write_text(_toml(COARSE))
    args = ["dp", "solve", "--config", str(config), "--leave-one-out", "--out", str(out), "-q"]
    return main([*args, *extra])


def test_a_task_runs_in_its_own_folder_and_sends_back_what_it_wrote(tmp_path):
    inputs = {"dp/given.txt": b"input"}
    output = run_task(_copy_task, ("dp/given.txt", "rl/made.txt"), inputs)
    assert output.error is None and output.value == "input"
    assert output.files == {"rl/made.txt": b"input"}, "inputs left unchanged do not come back"
    assert not Path(output.folder).exists(), "the task's folder is removed"
    dest = {"dp": tmp_path / "tables", "rl": tmp_path / "models"}
    assert destination(dest, "rl/x/y.onnx") == tmp_path / "models" / "x" / "y.onnx"
    with pytest.raises(EcoAccError, match="outside the folders"):
        destination(dest, "adp/z.onnx")


def _copy_task(folder: Path, source: str, target: str) -> str:
    text = (folder / source).read_text()
    (folder / target).parent.mkdir(parents=True)
    (folder / target).write_text(text)
    return text


def test_a_failed_task_is_reported_with_its_key_and_the_others_finish(tmp_path):
    config = config_from_mapping(COARSE)
    good = table_tasks([(config, ("hwfet",))], tmp_path, sub="")
    bad = Task("bad-cycle", "DP nowhere", solve_table_task, (config, ("nowhere",), ""))
    outcome = run_tasks([bad, *good], tmp_path, progress=False)
    assert list(outcome.failed) == ["bad-cycle"] and "nowhere" in outcome.failed["bad-cycle"]
    assert list(outcome.outputs) == [good[0].key]
    assert (tmp_path / f"{good[0].key}.npz").is_file()
    with pytest.raises(EcoAccError, match=r"1 of 2 tasks failed.*\n  bad-cycle: .*nowhere"):
        outcome.raise_failures()
    assert table_tasks([(config, ("hwfet",))], tmp_path, sub="") == [], "solved: not run again"


def test_executor_options_are_checked():
    with pytest.raises(EcoAccError, match="unknown executor 'dask'"):
        ExecutorOptions("dask")
    with pytest.raises(EcoAccError, match="--ray-address needs --executor ray"):
        ExecutorOptions("local", "auto")


def test_the_cli_and_the_local_executor_do_not_import_ray(tmp_path):
    code = (
        "import sys\n"
        "from ecoacc_codegen.cli.main import main\n"
        "from ecoacc_codegen.executor import run_task, run_tasks\n"
        "main(['config', 'show'])\n"
        "assert 'ray' not in sys.modules, 'ray imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_dp_solve_on_ray_writes_the_same_tables_as_in_sequence(tmp_path, local_ray, capsys):
    assert _solve(tmp_path, str(tmp_path / "local")) == 0
    assert _solve(tmp_path, str(tmp_path / "ray"), "--executor", "ray") == 0
    local = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert len(local) == 6 and sorted(p.name for p in (tmp_path / "ray").iterdir()) == local
    for name in local:
        a, b = tmp_path / "local" / name, tmp_path / "ray" / name
        if name.endswith(".npz"):
            assert a.read_bytes() == b.read_bytes(), name
        else:
            assert _table_json(a) == _table_json(b), name
    capsys.readouterr()
    assert _solve(tmp_path, str(tmp_path / "ray"), "--executor", "ray") == 0
    assert capsys.readouterr().out.count("already solved (same inputs hash), reused") == 3


def test_a_failed_ray_task_is_reported_and_the_others_complete(tmp_path, local_ray):
    config = config_from_mapping(COARSE)
    good = table_tasks([(config, ("hwfet",)), (config, ("us06",))], tmp_path, sub="")
    bad = Task("bad-cycle", "DP nowhere", solve_table_task, (config, ("nowhere",), ""))
    outcome = run_tasks([good[0], bad, good[1]], tmp_path, local_ray, progress=False)
    assert list(outcome.failed) == ["bad-cycle"] and "nowhere" in outcome.failed["bad-cycle"]
    assert sorted(outcome.outputs) == sorted(t.key for t in good)
    assert all((tmp_path / f"{t.key}.npz").is_file() for t in good)
    assert {o.pid for o in outcome.outputs.values()} != {os.getpid()}, "run by Ray workers"


def test_evaluate_on_ray_gives_the_rows_of_the_sequence(tmp_path, local_ray, capsys):
    config = tmp_path / "coarse.toml"
    config.write_text(_toml(COARSE))
    args = ["evaluate", "--config", str(config), "--policy", "front,idm,dp1", "--cycle"]
    args += ["hwfet,us06", "--protocol", "both", "--no-oracle", "--json"]
    assert main([*args, "--artifacts", str(tmp_path / "a")]) == 0
    local = json.loads(capsys.readouterr().out)
    assert main([*args, "--artifacts", str(tmp_path / "b"), "--executor", "ray"]) == 0
    assert json.loads(capsys.readouterr().out) == local
    assert [(r["cycle"], r["protocol"], r["policy"]) for r in local][:3] == [
        ("hwfet", "paper", "front"),
        ("hwfet", "paper", "idm"),
        ("hwfet", "paper", "dp1"),
    ]
    tables = sorted(p.name for p in (tmp_path / "b" / "dp").iterdir())
    assert tables == sorted(p.name for p in (tmp_path / "a" / "dp").iterdir()) and tables


@pytest.mark.slow
def test_rl_train_on_ray_gives_the_same_models(tmp_path, local_ray, capsys):
    config = tmp_path / "tiny.toml"
    # one training cycle and one short validation trace: the same path, a quarter of the runs
    validation = {"cycles": ["tsdc42648"], "reversed_training_cycles": False}
    config.write_text(config_to_toml(config_from_mapping({**TINY_RL, "validation": validation})))
    args = ["rl", "train", "--algo", "dqn,ddpg", "--config", str(config), "--no-progress"]
    args += ["--episodes", "2", "--tables", str(tmp_path / "dp"), "--train-cycles", "hwfet"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    out = capsys.readouterr().out
    assert out.count("teacher dp2") == 4, "both runs print both models' summaries"
    models = sorted(p.name for p in (tmp_path / "local").glob("*.onnx"))
    assert len(models) == 2 and sorted(p.name for p in (tmp_path / "ray").glob("*.onnx")) == models
    for name in models:
        local, ray = tmp_path / "local" / name, tmp_path / "ray" / name
        assert local.read_bytes() == ray.read_bytes(), f"{name}: seeded, single-threaded"
        a, b = (json.loads(p.with_suffix(".json").read_text()) for p in (local, ray))
        assert a["episodes"] == b["episodes"] and a["evaluations"] == b["evaluations"]
        assert (tmp_path / "ray" / "checkpoints" / local.stem / "final.zip").is_file()
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    assert capsys.readouterr().out.count("already, reused") == 2


def test_dp_refine_on_ray_gives_the_rows_of_the_sequence(tmp_path, local_ray):
    config = tmp_path / "coarse.toml"
    config.write_text(_toml(COARSE))
    args = ["dp", "refine", "--config", str(config), "--grids", "40x2,40x4", "--cycle", "us06"]
    args += ["--artifacts", str(tmp_path / "a"), "-q"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    local = json.loads((tmp_path / "local" / "refinement.json").read_text())
    assert json.loads((tmp_path / "ray" / "refinement.json").read_text()) == local
    assert [(r["grid"], r["policy"]) for r in local] == [
        ("40 m x 2 m/s", "dp1"),
        ("40 m x 2 m/s", "dp2"),
        ("40 m x 4 m/s", "dp1"),
        ("40 m x 4 m/s", "dp2"),
    ]
    assert len(list((tmp_path / "a" / "dp").glob("*.npz"))) == 2, "one table per grid"


@pytest.mark.slow
def test_adp_train_per_training_set_on_ray_gives_the_same_networks(tmp_path, local_ray):
    config = tmp_path / "tiny.toml"
    config.write_text(_toml(TINY_ADP))
    args = ["adp", "train", "--config", str(config), "--train-cycles", "hwfet,us06"]
    args += ["--leave-one-out", "-q"]
    assert main([*args, "--artifacts", str(tmp_path / "a"), "--out", str(tmp_path / "l")]) == 0
    ray_args = ["--artifacts", str(tmp_path / "b"), "--out", str(tmp_path / "r")]
    assert main([*args, *ray_args, "--executor", "ray"]) == 0
    local = sorted(p.name for p in (tmp_path / "l").glob("*.onnx"))
    assert len(local) == 2, "one network per training set (each cycle left out)"
    assert sorted(p.name for p in (tmp_path / "r").glob("*.onnx")) == local
    for name in local:
        a, b = (json.loads((tmp_path / d / name).with_suffix(".json").read_text()) for d in "lr")
        assert a["metadata"]["table_content_hash"] == b["metadata"]["table_content_hash"]
        assert a["training"]["holdout_rrmse"] == pytest.approx(
            b["training"]["holdout_rrmse"], rel=1e-6
        )
    tables = sorted(p.name for p in (tmp_path / "b" / "dp").glob("*.npz"))
    assert tables == sorted(p.name for p in (tmp_path / "a" / "dp").glob("*.npz")) and tables


def test_evaluations_list_each_missing_artefact_once(tmp_path):
    config = config_from_mapping(
        {**TINY_ADP, "dp": {**TINY_ADP["dp"], "training": "leave-one-out"}}
    )
    jobs = [
        EvalJob(f"{c}:{p}", config, ("dp1", "adp"), load_cycle(c), p)
        for c in ("hwfet", "us06")
        for p in ("paper", "trip")
    ]
    needs = evaluation_needs(jobs, tmp_path)
    assert sorted(s for _, s in needs.adp) == [("hwfet", "wltc3b"), ("us06", "wltc3b")]
    tables = needs.phases(folders(tmp_path))[0]()
    assert sorted(t.args[1] for t in tables) == [("hwfet", "wltc3b"), ("us06", "wltc3b")]
