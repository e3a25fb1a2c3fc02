"""ecoacc-export: the exporter's behaviour, the C it writes, and the golden outputs.

The golden tests compile the committed ``generated/`` folder with gcc, clang and
the PowerPC cross compiler (run under qemu-ppc, big-endian) and compare the
harness answers with ``tests/golden`` (Python references).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
from c_harness import (
    GENERATED,
    build,
    command_lines,
    golden,
    have,
    parse_floats,
    run_harness,
    step_outputs,
)
from coarse_config import COARSE, TINY_DAGGER
from onnx import TensorProto, helper, numpy_helper

from ecoacc_codegen.cli.export_cmd import main as export_main
from ecoacc_codegen.cli.main import main as cli_main
from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.dp.table import ensure_value_table, training_cycles
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.export import exporter, lut
from ecoacc_codegen.export.cformat import c_double, c_float
from ecoacc_codegen.export.components import step_policies
from ecoacc_codegen.export.folder import check_export_folder, config_record, default_export_folder
from ecoacc_codegen.export.lut import UINT16_INFEASIBLE, build_table_export
from ecoacc_codegen.export.onnx_c import load_network, reference_forward
from ecoacc_codegen.model import build_models
from ecoacc_codegen.pipeline import PipelineOptions, export_folder
from ecoacc_codegen.verify.checks import export_checked

COMPILERS = {"gcc": "gcc", "clang": "clang", "ppc": "powerpc-linux-gnu-gcc"}
POLICY_TOLERANCE_N = 1e-6  # the same decision, computed in C instead of numpy
#: DQN/DDPG: the network's float32 output is the command, and onnxruntime sums in another
#: order than the C's sequential loop: the networks' tolerance (1e-5 relative), in N
RL_POLICY_TOLERANCE = (1e-5, 1e-2)
#: Under qemu, ADP (81 network evaluations a step) runs on the first steps of its golden
#: sequence only; natively it runs them all, bad inputs included.
QEMU_ADP_STEPS = 30


def _require(toolchain: str) -> None:
    if not have(COMPILERS[toolchain]) or (toolchain == "ppc" and not have("qemu-ppc")):
        pytest.skip(f"{COMPILERS[toolchain]} (or qemu-ppc) not installed: run scripts/setup.sh")


@pytest.fixture(scope="module", params=["gcc", "clang", "ppc"])
def harness(request, tmp_path_factory):
    _require(request.param)
    build_dir = tmp_path_factory.mktemp(f"build-{request.param}")
    return request.param, build(GENERATED, build_dir, request.param)


def _golden_policies() -> list[str]:
    manifest = json.loads((GENERATED / "manifest.json").read_text())
    return step_policies(manifest)


def _golden_networks() -> list[str]:
    manifest = json.loads((GENERATED / "manifest.json").read_text())
    return [n[4:] for n in manifest["components"] if n.startswith("net_")]


# --- golden outputs -------------------------------------------------------------------


def test_value_table_lookup_equals_the_python_interpolation(harness):
    toolchain, binary = harness
    data = golden("table")
    got = [
        float.fromhex(x)
        for x in run_harness(binary, command_lines("table", data["inputs"]), toolchain)
    ]
    np.testing.assert_array_equal(got, data["outputs"])


@pytest.mark.parametrize("policy", _golden_policies())
def test_step_functions_take_the_python_controllers_decisions(harness, policy):
    toolchain, binary = harness
    data = golden(policy)
    rows = QEMU_ADP_STEPS if toolchain == "ppc" and policy == "adp" else len(data["inputs"])
    lines = command_lines(policy, data["inputs"][:rows])
    got = step_outputs(run_harness(binary, lines, toolchain))
    want = np.array(data["outputs"][:rows])
    np.testing.assert_array_equal(got[:, 2], want[:, 2], err_msg="status codes differ")
    rtol, atol = RL_POLICY_TOLERANCE if policy in ("dqn", "ddpg") else (1e-9, POLICY_TOLERANCE_N)
    np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=rtol, atol=atol)
    assert np.all(np.isfinite(got[:, :2]))
    assert np.all(got[:, 1] >= 0.0) and np.all(got[:, 0] * got[:, 1] <= 0.0)


@pytest.mark.parametrize("network", _golden_networks())
def test_networks_agree_with_onnxruntime(harness, network):
    toolchain, binary = harness
    data = golden(f"net_{network}")
    lines = [" ".join([f"net_{network}", *map(repr, row)]) for row in data["inputs"]]
    answers = np.array([parse_floats(line) for line in run_harness(binary, lines, toolchain)])
    assert np.all(answers[:, 0] == 0), "status must be 0 for finite inputs"
    got, want = answers[:, 1:], np.array(data["outputs"])
    # each output relative to its own largest value; an output that is 0 on every input
    # (DDPG's brake force where the actor never brakes) relative to the network's largest
    column_max = np.abs(want).max(axis=0)
    scale = np.where(column_max > 0.0, column_max, np.abs(want).max())
    normwise = np.abs(got - want).max(axis=0) / scale
    assert np.all(normwise <= 1e-5), normwise


def test_powerpc_build_gives_the_same_bits_as_x86(tmp_path):
    _require("ppc")
    _require("gcc")
    x86 = build(GENERATED, tmp_path / "x86", "gcc")
    ppc = build(GENERATED, tmp_path / "ppc", "ppc")
    lines = command_lines("table", golden("table")["inputs"][:50])
    for policy in _golden_policies():
        inputs = golden(policy)["inputs"]
        lines += command_lines(policy, inputs[:QEMU_ADP_STEPS] if policy == "adp" else inputs)
    for network in _golden_networks():
        lines += [
            " ".join([f"net_{network}", *map(repr, r)]) for r in golden(f"net_{network}")["inputs"]
        ]
    assert run_harness(ppc, lines, "ppc") == run_harness(x86, lines, "gcc")


def test_step_state_is_per_instance_and_reset_restarts_it(tmp_path):
    _require("gcc")
    binary = build(GENERATED, tmp_path / "b", "gcc")
    if "dp2" not in _golden_policies():
        pytest.skip("no DP-II in this export")
    first = run_harness(binary, ["dp2 60 10 12 1", "dp2 60 10 14 1"])
    again = run_harness(binary, ["dp2 60 10 12 1", "reset dp2", "dp2 60 10 14 1"])
    assert again[0] == first[0]
    assert again[2] != first[1]  # without the previous sample the trend is zero


# --- the exporter ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def coarse_config():
    return config_from_mapping(COARSE)


def _export(config, artifacts: Path, out: Path, **kwargs):
    request = exporter.ExportRequest(
        policies=kwargs.pop("policies", ("dp1", "dp2")), closed_loop=False, explicit=True, **kwargs
    )
    return export_checked(config, artifacts, out, request, progress=lambda _: None)


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


def _digest(folder: Path) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in _files(folder)
    }


def test_export_is_byte_identical_and_builds(tmp_path, coarse_config):
    _export(coarse_config, tmp_path / "art", tmp_path / "a", table_dtype="float32")
    _export(coarse_config, tmp_path / "art", tmp_path / "b", table_dtype="float32")
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert set(manifest["files"]) == set(_digest(tmp_path / "a")) - {"manifest.json"}
    text = "".join(p.read_text() for p in _files(tmp_path / "a"))
    assert str(tmp_path) not in text and "malloc" not in text
    if have("gcc"):
        build(tmp_path / "a", tmp_path / "build", "gcc")


def test_failed_export_leaves_the_previous_output(tmp_path, coarse_config, monkeypatch):
    out = tmp_path / "out"
    _export(coarse_config, tmp_path / "art", out)
    before = _digest(out)

    def broken(*args, **kwargs):
        raise EcoAccError("simulated failure half-way")

    monkeypatch.setattr(exporter, "dp_policy_component", broken)
    with pytest.raises(EcoAccError):
        _export(coarse_config, tmp_path / "art", out)
    assert _digest(out) == before
    assert not any(p.name.startswith(".out.") for p in tmp_path.iterdir())


# --- the output folder: whose export it holds ------------------------------------------

COARSE_TOML = "[dp]\n" + "".join(f"{k} = {v}\n" for k, v in COARSE["dp"].items())


def _default_car_export(folder: Path) -> dict[str, str]:
    """``folder`` as a copy of the committed export's manifest and README, recording the
    defaults; returns its digest."""
    folder.mkdir(parents=True)
    manifest = json.loads((GENERATED / "manifest.json").read_text(encoding="utf-8"))
    manifest["config"] = config_record(Config())
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    (folder / "README.md").write_text((GENERATED / "README.md").read_text(encoding="utf-8"))
    return _digest(folder)


@pytest.fixture(scope="module")
def coarse_artifacts(tmp_path_factory):
    """An artefacts folder holding COARSE's DP table (solved once for the module)."""
    root = tmp_path_factory.mktemp("coarse-art")
    config = config_from_mapping(COARSE)
    ensure_value_table(config, build_models(config), training_cycles(config), root / "dp", False)
    return root


def _export_argv(config: Path, artifacts: Path, *more: str) -> list[str]:
    argv = ["--config", str(config), "--artifacts", str(artifacts), "--policy", "dp1,dp2"]
    return [*argv, "--no-closed-loop", "--table-grid", "solved", *more]


def test_an_export_refuses_a_folder_holding_another_configurations(tmp_path, capsys, write_file):
    out = tmp_path / "generated"
    before = _default_car_export(out)
    car = write_file("[vehicle]\nmass_kg = 1700.0\n", "my_car.toml")
    assert export_main(_export_argv(car, tmp_path / "art", "--out", str(out))) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1, errors
    assert errors[0].startswith(f"ecoacc-export: error: {out}/ holds the export of the defaults")
    assert "my_car.toml (config " in errors[0] and "--force" in errors[0]
    assert _digest(out) == before
    results = tmp_path / "results"
    argv = ["pipeline", "--config", str(car), "--generated", str(out), "--out", str(results)]
    assert cli_main([*argv, "--artifacts", str(tmp_path / "art")]) == 2  # before any work
    assert "holds the export of the defaults" in capsys.readouterr().err
    assert _digest(out) == before and not results.exists()


def test_force_replaces_another_configurations_export_and_says_what(
    tmp_path, capsys, write_file, coarse_artifacts
):
    out = tmp_path / "out"
    _default_car_export(out)
    coarse = write_file(COARSE_TOML, "coarse.toml")
    assert export_main(_export_argv(coarse, coarse_artifacts, "--out", str(out), "--force")) == 0
    warnings = capsys.readouterr().err.splitlines()
    assert warnings == [
        f"ecoacc-export: warning: replacing the export of the defaults in {out}/ (--force)"
    ]
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["config"] == config_record(load_config(coarse))
    assert manifest["config"]["name"] == "coarse.toml"
    # the same file, edited: its own export, replaced without --force and without a word
    write_file(COARSE_TOML + "[idm]\ntime_headway_s = 1.6\n", "coarse.toml")
    assert export_main(_export_argv(coarse, coarse_artifacts, "--out", str(out))) == 0
    assert capsys.readouterr().err == ""
    edited = json.loads((out / "manifest.json").read_text(encoding="utf-8"))["config"]
    assert edited["name"] == "coarse.toml" and edited["sha256"] != manifest["config"]["sha256"]


def test_a_config_without_out_exports_beside_the_default_folder(
    tmp_path, capsys, monkeypatch, write_file, coarse_artifacts
):
    monkeypatch.chdir(tmp_path)
    before = _default_car_export(tmp_path / "generated")
    coarse = write_file(COARSE_TOML, "my car.toml")
    assert export_main(_export_argv(coarse, coarse_artifacts)) == 0
    assert _digest(tmp_path / "generated") == before
    manifest = json.loads((tmp_path / "generated-my-car" / "manifest.json").read_text())
    assert manifest["config"]["name"] == "my car.toml"
    assert "to generated-my-car/" in capsys.readouterr().out


def test_the_default_export_folders(tmp_path, write_file):
    defaults_file = write_file("[vehicle]\nmass_kg = 1600.0\n", "same_as_defaults.toml")
    car = load_config(write_file("[vehicle]\nmass_kg = 1700.0\n", "my_car.toml"))
    assert load_config(defaults_file) == Config()
    assert default_export_folder(Config()) == Path("generated")
    assert default_export_folder(load_config(defaults_file)) == Path("generated")
    assert default_export_folder(car) == Path("generated-my_car")
    unnamed = config_from_mapping(COARSE)
    hashed = Path(f"generated-{config_record(unnamed)['sha256'][:12]}")
    assert default_export_folder(unnamed) == hashed
    options = PipelineOptions(out=tmp_path / "results", cycles=["us06"], artifacts=tmp_path)
    assert export_folder(Config(), options) == Path("generated")
    assert export_folder(car, options) == tmp_path / "results" / "generated"
    explicit = replace(options, generated=tmp_path / "c")
    assert export_folder(car, explicit) == tmp_path / "c"


SAME = "<the hash of the config asked for>"


@pytest.mark.parametrize(
    "manifest, holds",
    [
        (None, None),  # an empty folder
        ({"config": {"name": "my_car.toml", "sha256": SAME}}, None),
        ({"config": {"name": "my_car.toml", "sha256": "edited"}}, None),  # same file name
        ({"config": {"name": "renamed.toml", "sha256": SAME}}, None),  # same values
        ({"config": {"name": None, "sha256": "other"}}, "the export of config other"),
        ({"config": {"name": "b.toml", "sha256": "abc"}}, "the export of b.toml (config abc)"),
        ({"files": {}}, "an export that does not record its configuration (an older toolkit's)"),
        ("not json", "an export with an unreadable manifest.json"),
    ],
)
def test_whose_export_a_folder_holds(tmp_path, write_file, manifest, holds):
    car = load_config(write_file("[vehicle]\nmass_kg = 1700.0\n", "my_car.toml"))
    folder = tmp_path / "out"
    folder.mkdir()
    if manifest is not None:
        text = json.dumps(manifest) if isinstance(manifest, dict) else manifest
        text = text.replace(SAME, config_record(car)["sha256"])
        (folder / "manifest.json").write_text(text, encoding="utf-8")
    assert check_export_folder(folder, car, force=True) == holds
    if holds is not None:
        with pytest.raises(EcoAccError, match=re.escape(f"{folder}/ holds {holds}; this export")):
            check_export_folder(folder, car, force=False)


def test_a_folder_that_is_no_export_is_refused(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(EcoAccError, match=r"holds files that are no export \(no manifest.json\)"):
        check_export_folder(tmp_path / "mine", Config(), force=False)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--policy", "dp9"], "unknown policy 'dp9'"),
        (["--table-grid", "10"], "--table-grid must be GAP_M,SPEED_MPS"),
        (["--table-grid", "a,b"], "--table-grid must be GAP_M,SPEED_MPS"),
        (["--table-grid=-1,2"], "steps must be > 0"),
        (["--table-grid", "1,0.5"], "finer than the solved table"),
        (["--policy", "dqn"], "no trained dqn model"),
        (["--policy", "adp"], "no ADP value network for table"),
    ],
)
def test_bad_requests_fail_with_one_line(tmp_path, capsys, argv, message, write_file):
    dp = "".join(f"{k} = {v}\n" for k, v in COARSE["dp"].items())
    config = write_file(f"[dp]\n{dp}[rl]\nseed = 12345\n")  # no shipped model fits these
    args = [
        "--config",
        str(config),
        "--artifacts",
        str(tmp_path / "art"),
        "--out",
        str(tmp_path / "out"),
        "--no-closed-loop",
        *argv,
    ]
    assert export_main(args) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if x.startswith("ecoacc-export")]
    assert len(errors) == 1 and message in errors[0], errors
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_rl_step_functions_follow_the_python_policies(tmp_path, coarse_config):
    """DQN and DDPG exported from tiny training runs: C step = Python policy + C checks."""
    _require("gcc")
    from ecoacc_codegen.model import build_models
    from ecoacc_codegen.rl.artifact import train_rl_model
    from ecoacc_codegen.rl.onnx_export import OnnxForcePolicyModel
    from ecoacc_codegen.rl.policy import RlPolicy
    from ecoacc_codegen.verify.golden import policy_inputs, policy_vectors
    from ecoacc_codegen.verify.reference import ReferenceStep

    tiny = {
        "episodes": 3,
        "learning_starts": 50,
        "actor_units": 16,
        "critic_units": 16,
        "eval_every_episodes": 3,
        **TINY_DAGGER,
    }
    config = config_from_mapping({**COARSE, "rl": tiny})
    for algo in ("dqn", "ddpg"):
        train_rl_model(
            algo, config, config.rl.train_cycles, tmp_path / "art" / "rl", progress=False
        )
    _export(config, tmp_path / "art", tmp_path / "out", policies=("dqn", "ddpg"))
    binary = build(tmp_path / "out", tmp_path / "build", "gcc")
    models = build_models(config)
    rows = policy_inputs(models, config, np.random.default_rng(0))
    for algo in ("dqn", "ddpg"):
        (path,) = (tmp_path / "art" / "rl").glob(f"{algo}-*.onnx")
        ref = ReferenceStep(RlPolicy(OnnxForcePolicyModel(path)), models, config, True)
        data = policy_vectors(ref, rows)
        got = step_outputs(run_harness(binary, command_lines(algo, data["inputs"])))
        want = np.array(data["outputs"])
        np.testing.assert_array_equal(got[:, 2], want[:, 2])
        # onnxruntime (Python) and the C loop sum in other orders: float32-level agreement
        np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=1e-4, atol=0.05)


def test_the_road_profiles_adp_step_follows_the_python_controller(tmp_path):
    """The road profile's shipped ADP network exported: its C step (the priced far limit,
    level 0 within the comfort limits, the command layer) gives the Python controller's
    commands, with states beyond the largest gap among the inputs."""
    _require("gcc")
    from ecoacc_codegen.adp.artifact import shipped_adp_model
    from ecoacc_codegen.adp.controller import AdpForwardPolicy
    from ecoacc_codegen.adp.onnx_model import OnnxValueFunction
    from ecoacc_codegen.verify.golden import policy_inputs, policy_vectors
    from ecoacc_codegen.verify.reference import ReferenceStep

    config = load_config("builtin:road")
    models = build_models(config)
    shipped = shipped_adp_model(config, models)
    assert shipped is not None, "the road profile's ADP network is not shipped for today's table"
    value_fn = OnnxValueFunction(shipped)
    _export(config, tmp_path / "art", tmp_path / "out", policies=("adp",))
    binary = build(tmp_path / "out", tmp_path / "build", "gcc")
    rows = policy_inputs(models, config, np.random.default_rng(0))
    assert np.sum(rows[:, 0] > config.constraints.gap_max_m) > 10
    ref = ReferenceStep(AdpForwardPolicy(value_fn, models, config), models, config, True)
    data = policy_vectors(ref, rows)
    got = step_outputs(run_harness(binary, command_lines("adp", data["inputs"])))
    want = np.array(data["outputs"])
    np.testing.assert_array_equal(got[:, 2], want[:, 2])
    np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=1e-9, atol=POLICY_TOLERANCE_N)


def test_a_network_trained_on_another_table_is_refused(tmp_path, coarse_config):
    import shutil

    from ecoacc_codegen.adp.artifact import adp_table_key, model_stem, shipped_adp_model
    from ecoacc_codegen.dp.table import training_cycles
    from ecoacc_codegen.model import build_models

    models = build_models(coarse_config)
    key = adp_table_key(coarse_config, models, training_cycles(coarse_config))
    shipped = shipped_adp_model(Config(), build_models(Config()))
    (tmp_path / "art" / "adp").mkdir(parents=True)
    shutil.copy(shipped, tmp_path / "art" / "adp" / f"{model_stem(key, coarse_config)}.onnx")
    shipped_key = shipped.name.split("-")[1]
    with pytest.raises(EcoAccError, match=f"trained on table {shipped_key}"):
        _export(coarse_config, tmp_path / "art", tmp_path / "out", policies=("adp",))
    assert not (tmp_path / "out").exists()


def test_uint16_table_codes_and_resampling(coarse_config, tmp_path):
    from ecoacc_codegen.dp.table import ensure_value_table, training_cycles
    from ecoacc_codegen.model import build_models

    models = build_models(coarse_config)
    table = ensure_value_table(
        coarse_config, models, training_cycles(coarse_config), tmp_path / "dp", progress=False
    )
    coded = build_table_export(table, "uint16")
    infeasible = table.value_J >= 5e8
    assert np.array_equal(coded.codes == UINT16_INFEASIBLE, infeasible)
    back = coded.dequantised()
    small = table.value_J < 0.02 * 1e9
    assert np.max(np.abs(back - table.value_J)[small]) <= coded.scale_J / 2 + 1e-6
    assert coded.rom_bytes == table.value_J.size * 2
    coarse = build_table_export(table, "float32", (80.0, 4.0))
    assert coarse.layout == "split" and [a.n for a in coarse.axes] == [26, 11, 11]
    assert coarse.rom_bytes == 26 * 11 * 11 * 4 + 2 * 2 * table.speed.n * table.front_speed.n
    # the split layout keeps the feasible set of the solved grid exactly
    g, s, f = np.meshgrid(*(a.points for a in table.axes), indexing="ij")
    assert np.array_equal(coarse.lookup(g, s, f) >= 5e8, infeasible)


def test_the_split_layout_on_the_solved_grid_reads_the_solved_table(coarse_config, tmp_path):
    """The quadratic trend comes back as the solved grid's chords: on the solved grid the
    split layout reads what the solved table's trilinear interpolation reads, between the
    grid points too (the trend added as a parabola differs by q h^2 w (1 - w))."""
    from ecoacc_codegen.dp.grid import interp_trilinear
    from ecoacc_codegen.dp.table import ensure_value_table, training_cycles
    from ecoacc_codegen.model import build_models

    models = build_models(coarse_config)
    table = ensure_value_table(
        coarse_config, models, training_cycles(coarse_config), tmp_path / "dp", progress=False
    )
    steps = (table.gap.step, table.speed.step, table.front_speed.step)
    split = build_table_export(table, "float64", steps, (0, 0))
    assert split.layout == "split" and any(q != 0.0 for q in split.quadratic_J)
    rng = np.random.default_rng(0)
    g, s, f = (rng.uniform(a.min, a.max, 20_000) for a in table.axes)
    want = interp_trilinear(table.value_J, table.axes, g, s, f)
    capped = interp_trilinear((table.value_J >= 0.02 * 1e9).astype(float), table.axes, g, s, f)
    inside = capped == 0.0  # every corner feasible and below the coded range's cap
    assert inside.sum() > 5_000
    np.testing.assert_allclose(split.lookup(g, s, f)[inside], want[inside], rtol=1e-12, atol=1e-6)


def test_the_split_layout_continues_each_column_over_its_soft_barrier():
    from ecoacc_codegen.export.lut import SLOPE_CELLS, continued_columns

    gap = np.arange(40.0)
    interior = 5.0e6 + 1.0e3 * gap + 20.0 * gap**2  # a smooth column, J
    column = interior.copy()
    column[:2] = 1e9  # infeasible
    column[2:5] += [3e8, 1e8, 2e7]  # the soft barrier below: three steep cells
    column[30:36] += 1e7 * np.arange(1, 7)  # above: six cells
    column[36:] = 1e9
    table = np.stack([column, np.full(40, 1e9)], axis=1)[:, :, None]
    got = continued_columns(table, (3, 6))
    np.testing.assert_array_equal(got[5:30, 0, 0], column[5:30])  # the interior as it is
    low, high = 5, 29
    slope_low = (interior[low + SLOPE_CELLS] - interior[low]) / SLOPE_CELLS
    slope_high = (interior[high] - interior[high - SLOPE_CELLS]) / SLOPE_CELLS
    floor = interior[low]  # the table's smallest feasible value: no continuation goes below
    np.testing.assert_allclose(
        got[:low, 0, 0], np.maximum(interior[low] + slope_low * (gap[:low] - low), floor)
    )
    assert got[0, 0, 0] == floor > interior[low] + slope_low * (0 - low)
    np.testing.assert_allclose(
        got[high + 1 :, 0, 0], interior[high] + slope_high * (gap[high + 1 :] - high)
    )
    assert np.all(np.isnan(got[:, 1, 0]))  # no feasible state: nothing to continue
    # a column shorter than its soft barrier keeps its own ends
    short = np.full(40, 1e9)
    short[10:14] = [4e6, 5e6, 6e6, 7e6]
    kept = continued_columns(short[:, None, None], (3, 6))[:, 0, 0]
    np.testing.assert_array_equal(kept[10:14], short[10:14])
    np.testing.assert_allclose(kept[:10], 4e6)  # its slope, floored at its smallest value
    np.testing.assert_allclose(kept[14:], 7e6 + 1e6 * (gap[14:] - 13))


def test_the_coding_takes_the_smallest_candidate_within_tolerance(
    coarse_config, tmp_path, monkeypatch, caplog
):
    """choose_coding with the closed loop stubbed: candidates from the smallest ROM up, the
    soft-barrier widths in their order on each grid, the first within tolerance taken; with
    none, the closest one and a warning."""
    from ecoacc_codegen.dp.expected import expected_value_table
    from ecoacc_codegen.dp.table import ensure_value_table, training_cycles
    from ecoacc_codegen.model import build_models
    from ecoacc_codegen.verify import coding

    models = build_models(coarse_config)
    table = ensure_value_table(
        coarse_config, models, training_cycles(coarse_config), tmp_path / "dp", progress=False
    )
    expected = expected_value_table(table, coarse_config)
    monkeypatch.setattr(coding, "CANDIDATE_GRIDS", ((120.0, 4.0, 4.0), (80.0, 4.0, 4.0)))
    monkeypatch.setattr(coding, "BARRIER_CELLS", ((3, 8), (2, 10)))
    tried = []

    def fake_changes(figures):
        def changes(_table, value, _expected, _models, _config, _baseline):
            tried.append((value.axes[0].n, value.barrier_cells))
            largest = figures[len(tried) - 1]
            return {"dp1": {"us06": largest}, "dp2": {"us06": -0.01}}

        return changes

    monkeypatch.setattr(coding, "float64_km_per_kwh", lambda *args: {})
    monkeypatch.setattr(coding, "coding_changes", fake_changes([0.5, 0.15, 0.1, 0.1]))
    chosen = coding.choose_coding(table, expected, models, coarse_config, "uint16", lambda _: None)
    coarse, fine = 18, 26  # gap points at 120 m and 80 m over 0..2000 m
    assert tried == [(coarse, (3, 8)), (coarse, (2, 10))]
    assert chosen.within_tolerance and chosen.value_export.barrier_cells == (2, 10)
    assert chosen.report()["chosen_barrier_cells"] == [2, 10]
    tried.clear()
    monkeypatch.setattr(coding, "coding_changes", fake_changes([0.5, 0.4, 0.3, 0.6]))
    with caplog.at_level("WARNING"):
        chosen = coding.choose_coding(
            table, expected, models, coarse_config, "uint16", lambda _: None
        )
    assert [n for n, _ in tried] == [coarse, coarse, fine, fine]
    assert not chosen.within_tolerance
    assert (chosen.value_export.axes[0].n, chosen.value_export.barrier_cells) == (fine, (3, 8))
    assert [c["largest_change_pct"] for c in chosen.report()["candidates"]] == [0.5, 0.4, 0.3, 0.6]
    assert "no table coding" in caplog.text


def test_the_golden_data_reads_the_table_the_export_coded(coarse_config, tmp_path):
    """A coding with other soft-barrier widths than the default: the golden table vectors
    and DP-I's are those of the coded tables the export holds (its manifest's record)."""
    from ecoacc_codegen.dp.expected import expected_value_table
    from ecoacc_codegen.verify import coding, golden
    from ecoacc_codegen.verify.checks import EXPORT_CHECKS

    grid, cells = (120.0, 4.0, 4.0), (2, 10)

    def chosen(table, expected, _models, _config, storage, _progress):
        value = build_table_export(table, storage, grid, cells)
        return coding.Coding(grid, value, build_table_export(expected, storage, grid, cells), True)

    checks = replace(
        EXPORT_CHECKS,
        choose_coding=chosen,
        closed_loop_change=lambda *_: {},
        footprints=lambda _folder: {},
    )
    request = exporter.ExportRequest(policies=("dp1",), explicit=True, dbc=None)
    art, out = tmp_path / "art", tmp_path / "out"
    result = exporter.export_policies(coarse_config, art, out, request, checks=checks)
    assert result.manifest["value_table"]["barrier_cells"] == list(cells)
    golden.write_golden(out, tmp_path / "golden", coarse_config, art)

    models = build_models(coarse_config)
    table = ensure_value_table(coarse_config, models, training_cycles(coarse_config), art / "dp")
    vectors = {}
    for barrier in (cells, lut.DEFAULT_BARRIER_CELLS):
        rng = np.random.default_rng(golden.SEED)
        golden.policy_inputs(models, coarse_config, rng)
        vectors[barrier] = golden.table_vectors(
            build_table_export(table, "uint16", grid, barrier), rng
        )
    assert vectors[cells] != vectors[lut.DEFAULT_BARRIER_CELLS]  # the widths matter here
    written = json.loads((tmp_path / "golden" / "table.json").read_text())
    assert written == json.loads(json.dumps(vectors[cells]))
    expected = build_table_export(expected_value_table(table, coarse_config), "uint16", grid, cells)
    assert (
        golden.recorded_table_export(
            expected_value_table(table, coarse_config),
            result.manifest,
            result.manifest["dp1_expected_table"],
        ).codes.tobytes()
        == expected.codes.tobytes()
    )


def test_the_candidates_within_the_budget_on_the_default_grid():
    """On the default solved grid (10 m x 1 x 1, 0..2000 m, 0..40 m/s) three grids fit
    65,536 bytes per table, each with every soft-barrier width, smallest ROM first."""
    from types import SimpleNamespace

    from ecoacc_codegen.dp.grid import UniformAxis
    from ecoacc_codegen.verify import coding

    gap, speed = UniformAxis.spanning(0.0, 2000.0, 10.0), UniformAxis.spanning(0.0, 40.0, 1.0)
    g = gap.points[:, None, None]
    value = np.broadcast_to(1e6 + 1e3 * g, (gap.n, speed.n, speed.n)).copy()
    value[0] = 1e9  # infeasible at zero gap
    table = SimpleNamespace(
        gap=gap,
        speed=speed,
        axes=(gap, speed, speed),
        value_J=value,
        content_hash="synthetic",
    )
    got = [
        (tuple(grid), v.barrier_cells, v.rom_bytes)
        for grid, v, _ in coding._candidates(table, table, "uint16")
    ]
    widths = coding.BARRIER_CELLS
    want = [((70.0, 1.0, 2.0), c, 58_384) for c in widths]
    want += [((35.0, 1.0, 4.0), c, 59_942) for c in widths]
    want += [((65.0, 1.0, 2.0), c, 61_828) for c in widths]
    assert got == want


# --- ONNX to C -------------------------------------------------------------------------


def _mlp_onnx(path: Path, op: str = "Relu", rng_seed: int = 3) -> Path:
    rng = np.random.default_rng(rng_seed)
    w1 = rng.normal(size=(16, 3)).astype(np.float32)
    w2 = rng.normal(size=(2, 16)).astype(np.float32)
    inits = [
        numpy_helper.from_array(w1, "w1"),
        numpy_helper.from_array(rng.normal(size=16).astype(np.float32), "b1"),
        numpy_helper.from_array(w2, "w2"),
        numpy_helper.from_array(rng.normal(size=2).astype(np.float32), "b2"),
    ]
    nodes = [
        helper.make_node("Gemm", ["x", "w1", "b1"], ["h"], transB=1),
        helper.make_node(op, ["h"], ["a"]),
        helper.make_node("Gemm", ["a", "w2", "b2"], ["y"], transB=1),
    ]
    graph = helper.make_graph(
        nodes,
        "mlp",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 2])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    meta = model.metadata_props.add()
    meta.key, meta.value = "input_ranges", json.dumps({"a": [-1, 1], "b": [-1, 1], "c": [-1, 1]})
    onnx.save(model, str(path))
    return path


def test_unsupported_operators_are_refused_by_name(tmp_path):
    path = _mlp_onnx(tmp_path / "softplus.onnx", op="Softplus")
    with pytest.raises(EcoAccError, match="unsupported ONNX operator Softplus"):
        load_network(path, "x")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(EcoAccError, match="not a valid ONNX model"):
        load_network(tmp_path / "junk.onnx", "x")


def test_generated_network_is_bit_identical_to_the_sequential_reference(tmp_path):
    _require("gcc")
    from ecoacc_codegen.export.components import network_component, runtime_component
    from ecoacc_codegen.export.render import environment

    net = load_network(_mlp_onnx(tmp_path / "m.onnx"), "tiny")
    comp = network_component(environment(), net, tmp_path / "m.onnx", "test network")
    runtime = runtime_component(environment(), tables=False, networks=True)
    folder = tmp_path / "src"
    folder.mkdir()
    for name, rendered in {**comp.files, **runtime.files}.items():
        (folder / name).write_text(rendered.text)
    (folder / "main.c").write_text(
        '#include <stdio.h>\n#include <stdlib.h>\n#include "ecoacc_net_tiny.h"\n'
        "int main(int argc, char **argv) {\n  float x[3], y[2]; int i;\n  (void)argc;\n"
        "  for (i = 0; i < 3; ++i) x[i] = strtof(argv[i + 1], NULL);\n"
        '  ecoacc_net_tiny_infer(x, y);\n  printf("%a %a\\n", (double)y[0], (double)y[1]);\n'
        "  return 0;\n}\n"
    )
    import subprocess

    exe = tmp_path / "tiny"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-O2",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-ffp-contract=off",
            "-o",
            str(exe),
            str(folder / "main.c"),
            str(folder / "ecoacc_net_tiny.c"),
            str(folder / "ecoacc_runtime_net.c"),
            "-lm",
        ],
        check=True,
    )
    rng = np.random.default_rng(0)
    for x in rng.uniform(-2, 2, size=(50, 3)).astype(np.float32):
        out = subprocess.run([str(exe), *map(repr, x.tolist())], capture_output=True, text=True)
        got = [float.fromhex(t) for t in out.stdout.split()]
        assert got == reference_forward(net, x).tolist()


def test_literals_round_trip():
    rng = np.random.default_rng(5)
    for v in rng.normal(scale=1e3, size=200):
        assert float(c_double(v)) == v
        assert np.float32(c_float(v)[:-1]) == np.float32(v)
    with pytest.raises(ValueError):
        c_double(float("nan"))


def test_casadi_emitter_translates_the_model_and_refuses_what_it_cannot():
    import casadi as ca

    from ecoacc_codegen.export.casadi_c import CFunction, emit

    x = ca.SX.sym("x")
    ok = CFunction("f", ca.Function("f", [x], [ca.fmax(x, 0.0) ** 2 + 1.0]), ("x_m",), ("y",), "y")
    text = emit(ok)
    assert text.startswith("/* y (from CasADi") and "double f(double x_m)" in text
    assert "fmax(" in text and "return r0;" in text
    bad = CFunction("g", ca.Function("g", [x], [ca.sin(x)]), ("x",), ("y",), "y")
    with pytest.raises(EcoAccError, match="OP_SIN"):
        emit(bad)


@pytest.mark.parametrize(
    ("storage", "grid"),
    [("float32", None), ("float64", None), ("float64", (80.0, 4.0)), ("uint16", (80.0, 4.0))],
)
def test_the_runtime_lookup_reads_every_storage_and_layout(coarse_config, tmp_path, storage, grid):
    """A table's descriptor and the runtime's lookup give the coded table's values, bit for
    bit, for each storage type, dense and split."""
    import ctypes
    import subprocess

    from ecoacc_codegen.export.cflags import CFLAGS
    from ecoacc_codegen.export.components import runtime_component, table_component
    from ecoacc_codegen.export.render import environment

    _require("gcc")
    models = build_models(coarse_config)
    table = ensure_value_table(
        coarse_config, models, training_cycles(coarse_config), tmp_path / "dp", progress=False
    )
    coded = build_table_export(table, storage, grid)
    assert coded.layout == ("dense" if grid is None else "split")
    env = environment()
    files = {**table_component(env, coded).files, **runtime_component(env, True, False).files}
    for name, rendered in files.items():
        (tmp_path / name).write_text(rendered.text)
    lib = tmp_path / "table.so"
    sources = [str(tmp_path / n) for n in files if n.endswith(".c")]
    cmd = ["gcc", *CFLAGS, "-O2", "-fPIC", "-shared", "-o", str(lib), *sources, "-lm"]
    subprocess.run(cmd, check=True)
    lookup = ctypes.CDLL(str(lib)).ecoacc_value_table_lookup
    lookup.restype, lookup.argtypes = ctypes.c_double, [ctypes.c_double] * 3
    rng = np.random.default_rng(1)
    states = rng.uniform([-50.0, -2.0, -2.0], [2100.0, 42.0, 42.0], size=(300, 3))
    got = [lookup(*s) for s in states]
    want = coded.lookup(states[:, 0], states[:, 1], states[:, 2])
    np.testing.assert_array_equal(got, want)
