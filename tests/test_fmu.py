"""The co-simulation FMUs (FMI 3.0 and FMI 2.0) of exported step functions, through FMPy.

A coarse-config export (DP-I and DP-II, seconds to solve) and, where the shipped RL models
are there, the default config's DQN and DDPG are built into FMUs in pytest's tmp_path;
then: FMPy's validation, ``simulate_fmu`` on an input table, a closed loop with the
toolkit's simulator as the plant that must give the software loop's commands bit for bit,
bad use (wrong step size, call order, NaN, valid = false), 200 instances in one process,
byte-identical rebuilds and a PowerPC 750 cross-build of the FMU sources.
"""

from __future__ import annotations

import itertools
import math
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from coarse_config import COARSE

fmpy = pytest.importorskip("fmpy")

from fmpy import read_model_description  # noqa: E402
from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from ecoacc_codegen.config import Config, config_from_mapping  # noqa: E402
from ecoacc_codegen.errors import EcoAccError  # noqa: E402
from ecoacc_codegen.export import exporter  # noqa: E402
from ecoacc_codegen.export.fmu import (  # noqa: E402
    BINARY_CFLAGS,
    BINARY_LDFLAGS,
    STEP_REFUSED_BIT,
    build_fmus,
    fmi_headers_dir,
)
from ecoacc_codegen.model import build_models  # noqa: E402
from ecoacc_codegen.step_api import Status  # noqa: E402
from ecoacc_codegen.verify.cbinding import ExportedC  # noqa: E402
from ecoacc_codegen.verify.checks import export_checked  # noqa: E402
from ecoacc_codegen.verify.fmu_check import (  # noqa: E402
    FmuInstance,
    bits,
    fmu_closed_loop,
)

CYCLES = ("hwfet", "us06", "wltc3b")
VERSIONS = ("3.0", "2.0")
PPC_CC = "powerpc-linux-gnu-gcc"


# --- fixtures: exports and their FMUs ---------------------------------------------------


def _export(config: Config, policies: tuple[str, ...], root: Path) -> Path:
    request = exporter.ExportRequest(
        policies=policies, closed_loop=False, table_grid=None, explicit=True
    )
    out = root / "generated"
    export_checked(config, root / "artifacts", out, request, progress=lambda _: None)
    return out


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """(config, export folder, {(policy, version): fmu}) of DP-I and DP-II on COARSE."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed: run scripts/setup.sh")
    config = config_from_mapping(COARSE)
    root = tmp_path_factory.mktemp("coarse")
    generated = _export(config, ("dp1", "dp2"), root)
    return config, generated, _fmus(generated, root / "fmus")


@pytest.fixture(scope="module")
def rl(tmp_path_factory):
    """The same for DQN and DDPG with the default config (their shipped models)."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed: run scripts/setup.sh")
    root = tmp_path_factory.mktemp("rl")
    try:
        generated = _export(Config(), ("dqn", "ddpg"), root)
    except EcoAccError as error:
        pytest.skip(f"no shipped RL models for the default config: {error}")
    return Config(), generated, _fmus(generated, root / "fmus")


def _fmus(generated: Path, out: Path) -> dict[tuple[str, str], Path]:
    paths = build_fmus(generated, out, progress=lambda _: None)
    fmus = {}
    for path in paths:
        version = "2.0" if path.stem.endswith("_fmi2") else "3.0"
        policy = path.stem.removeprefix("ecoacc_").removesuffix("_fmi2")
        fmus[policy, version] = path
    return fmus


# --- FMPy's low-level API, the same for both FMI versions -------------------------------


def _unzipped(fmu: Path, tmp_path: Path) -> Path:
    unzip_dir = tmp_path / f"unzip-{fmu.stem}"
    if not unzip_dir.is_dir():
        fmpy.extract(str(fmu), str(unzip_dir))
    return unzip_dir


def _instance(fmu: Path, tmp_path: Path, name: str = "instance") -> FmuInstance:
    return FmuInstance(fmu, _unzipped(fmu, tmp_path), name).instantiate()


_bits = bits


# --- the FMU files ----------------------------------------------------------------------


def test_every_fmu_passes_fmpy_validation(coarse):
    _, _, fmus = coarse
    for path in fmus.values():
        assert validate_fmu(str(path)) == [], path.name


def test_fmu_layout_units_and_step_size(coarse):
    config, _, fmus = coarse
    step_s = config.simulation.time_step_s
    for (policy, version), path in fmus.items():
        identifier = path.stem
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            assert names == sorted(names)
            assert all(info.date_time == (1980, 1, 1, 0, 0, 0) for info in zf.infolist())
            assert not any(n.startswith("/") or ".." in n or "\\" in n for n in names)
        platform = "x86_64-linux" if version == "3.0" else "linux64"
        assert f"binaries/{platform}/{identifier}.so" in names
        assert ("sources/buildDescription.xml" in names) == (version == "3.0")
        assert f"sources/ecoacc_{policy}.c" in names
        assert "sources/ecoacc_can.c" not in names  # only what the policy needs
        md = read_model_description(str(path))
        assert md.coSimulation.modelIdentifier == identifier
        assert md.coSimulation.canHandleVariableCommunicationStepSize is False
        assert md.coSimulation.canBeInstantiatedOnlyOncePerProcess is False
        assert float(md.defaultExperiment.stepSize) == step_s
        if version == "3.0":
            assert float(md.coSimulation.fixedInternalStepSize) == step_s
        units = {v.name: v.unit for v in md.modelVariables}
        assert units["gap_m"] == "m"
        assert units["speed_mps"] == units["front_speed_mps"] == "m/s"
        assert units["motor_force_N"] == units["brake_force_N"] == "N"
        types = {v.name: v.type for v in md.modelVariables}
        assert types["valid"] == "Boolean"
        assert types["status"] == ("UInt32" if version == "3.0" else "Integer")
        assert {u.name for u in md.unitDefinitions} >= {"m", "m/s", "N"}


def test_rebuilds_are_byte_identical_binary_included(coarse, tmp_path):
    _, generated, _ = coarse
    copy = tmp_path / "elsewhere" / "generated"
    shutil.copytree(generated, copy, ignore=shutil.ignore_patterns("build-*"))
    first = build_fmus(generated, tmp_path / "a", policies=["dp2"], progress=lambda _: None)
    again = build_fmus(copy, tmp_path / "b", policies=["dp2"], progress=lambda _: None)
    assert [p.name for p in first] == ["ecoacc_dp2.fmu", "ecoacc_dp2_fmi2.fmu"]
    for a, b in zip(first, again, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
        with zipfile.ZipFile(a) as zf:
            for name in zf.namelist():
                data = zf.read(name)
                assert b"/tmp/" not in data and str(generated).encode() not in data, name


def test_bad_build_requests_fail_with_one_line(coarse, tmp_path):
    _, generated, _ = coarse
    with pytest.raises(EcoAccError, match="no step function for adp"):
        build_fmus(generated, tmp_path, policies=["adp"], progress=lambda _: None)
    with pytest.raises(EcoAccError, match=r"FMI version '1\.0'"):
        build_fmus(generated, tmp_path, fmi_versions=["1.0"], progress=lambda _: None)
    with pytest.raises(EcoAccError, match="not an export folder"):
        build_fmus(tmp_path, tmp_path / "out", progress=lambda _: None)
    with pytest.raises(EcoAccError, match="prefix"):
        build_fmus(generated, tmp_path, prefix="Eco-ACC", progress=lambda _: None)
    assert not list(tmp_path.glob("*.fmu"))


# --- simulate_fmu and the step semantics ------------------------------------------------


def _input_table(step_s: float, n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    rows = []
    for k in range(n):
        gap = 5000.0 if k == 7 else float(rng.uniform(5.0, 120.0))  # 5000 m: clamped
        speed = -1.0 if k == 11 else float(rng.uniform(0.0, 30.0))  # < 0: clamped
        rows.append((k * step_s, gap, speed, float(rng.uniform(0.0, 30.0)), k % 9 != 4))
    dtype = [
        ("time", np.float64),
        ("gap_m", np.float64),
        ("speed_mps", np.float64),
        ("front_speed_mps", np.float64),
        ("valid", np.bool_),
    ]
    return np.array(rows, dtype=dtype)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("policy", ["dp1", "dp2"])
def test_simulate_fmu_holds_each_steps_command_until_the_next(coarse, policy, version):
    config, generated, fmus = coarse
    step_s = config.simulation.time_step_s
    table = _input_table(step_s, 30)
    result = fmpy.simulate_fmu(
        str(fmus[policy, version]),
        stop_time=float(table["time"][-1]),
        output_interval=step_s,
        input=table,
        output=["motor_force_N", "brake_force_N", "status"],
    )
    reference = ExportedC(generated).step_function(policy)
    want = [reference.step(r["gap_m"], r["speed_mps"], r["front_speed_mps"], int(r["valid"]))
            for r in table[:-1]]  # fmt: skip
    # doStep(t_k, h) steps on the inputs at t_k; the result row at t_k + h holds that command
    assert result["motor_force_N"][0] == 0.0 and result["status"][0] == 0
    np.testing.assert_array_equal(_bits(result["motor_force_N"][1:]), _bits([w[0] for w in want]))
    np.testing.assert_array_equal(_bits(result["brake_force_N"][1:]), _bits([w[1] for w in want]))
    np.testing.assert_array_equal(result["status"][1:], [w[2] for w in want])
    invalid = ~table["valid"][:-1]
    assert np.all(result["status"][1:][invalid] & Status.INPUT_INVALID)
    assert result["status"][8] & Status.INPUT_CLAMPED  # the 5000 m gap at t_7


# --- the closed loop: the simulator as the plant ----------------------------------------


def _closed_loop(setup, policy: str, version: str, cycle: str) -> None:
    config, generated, fmus = setup
    check = fmu_closed_loop(
        fmus[policy, version], generated, policy, cycle, build_models(config), config
    )
    assert check["identical_steps"] == check["steps"] > 0 and check["identical_trajectory"]
    assert check["km_per_kWh_difference"] == 0.0
    assert check["failed_steps"] == 0 and check["errors_logged"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("cycle", CYCLES)
@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("policy", ["dp1", "dp2"])
def test_closed_loop_gives_the_software_loops_commands_bit_for_bit(coarse, policy, version, cycle):
    _closed_loop(coarse, policy, version, cycle)


@pytest.mark.slow
@pytest.mark.parametrize("cycle", CYCLES)
@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("policy", ["dqn", "ddpg"])
def test_rl_closed_loop_gives_the_software_loops_commands_bit_for_bit(rl, policy, version, cycle):
    _closed_loop(rl, policy, version, cycle)


def test_rl_fmus_pass_fmpy_validation(rl):
    _, _, fmus = rl
    for path in fmus.values():
        assert validate_fmu(str(path)) == [], path.name


# --- bad use ----------------------------------------------------------------------------


def _errors(instance: FmuInstance) -> list[str]:
    return [text for status, category, text in instance.messages if status == 3]


@pytest.mark.parametrize("version", VERSIONS)
def test_a_wrong_step_size_is_refused_with_the_fallback_and_a_log(coarse, version, tmp_path):
    config, generated, fmus = coarse
    step_s = config.simulation.time_step_s
    fallback = ExportedC(generated).step_function("dp2")
    fallback_command = fallback.step(60.0, 12.0, 14.0, 0)[:2]
    inst = _instance(fmus["dp2", version], tmp_path)
    inputs = (60.0, 12.0, 14.0, True)
    try:
        for wrong_s in (0.5 * step_s, step_s * (1.0 + 1e-6), 2.0 * step_s, math.nan, -step_s, 0.0):
            inst.reset()
            assert inst.step(inputs, 0.0, step_s)[0] == 0
            inst.messages.clear()
            status, (motor, brake, bits) = inst.step(inputs, step_s, wrong_s)
            assert status == 3
            assert bits & STEP_REFUSED_BIT and bits & Status.INPUT_INVALID
            assert (motor, brake) == fallback_command
            assert any("communication step size" in text for text in _errors(inst))
        # refused until reset (only Get, Reset and FreeInstance are meaningful after an error)
        assert inst.do_step(2.0 * step_s, step_s) == 3
        assert any("error state" in text for text in _errors(inst))
        assert inst.outputs()[:2] == fallback_command
        inst.reset()
        fallback.reset()
        status, out = inst.step(inputs, 0.0, step_s)
        assert status == 0 and out == fallback.step(60.0, 12.0, 14.0, 1)
        # a master's rounding of the communication points is not a different step size
        assert inst.step(inputs, step_s, (3.0 * step_s + 1e-15) - 2.0 * step_s)[0] == 0
    finally:
        inst.free()


@pytest.mark.parametrize("version", VERSIONS)
def test_nan_and_invalid_inputs_give_the_fallback_and_a_logged_status(coarse, version, tmp_path):
    config, generated, fmus = coarse
    step_s = config.simulation.time_step_s
    reference = ExportedC(generated).step_function("dp1")
    inst = _instance(fmus["dp1", version], tmp_path)
    try:
        sequence = [
            (60.0, 12.0, 14.0, True),
            (math.nan, 12.0, 14.0, True),
            (60.0, math.inf, 14.0, True),
            (60.0, 12.0, -math.inf, True),
            (60.0, 12.0, 14.0, False),
            (math.nan, math.nan, math.nan, False),
            (60.0, 12.0, 14.0, True),
        ]
        statuses = [0]
        for k, inputs in enumerate(sequence):
            status, out = inst.step(inputs, k * step_s, step_s)
            want = reference.step(*inputs[:3], int(inputs[3]))
            assert status == 0 and out == want
            assert all(math.isfinite(x) for x in out[:2])
            assert bool(out[2] & Status.INPUT_INVALID) == (k in (1, 2, 3, 4, 5))
            statuses.append(out[2])
        warnings = [m for m in inst.messages if m[0] == 1]
        assert warnings and all(m[1] == "logStatusWarning" for m in warnings)
        assert f"status 0x{statuses[2]:08x}: invalid flag" in warnings[0][2]
        assert "t = 1 s" in warnings[0][2]
        # each change to a fallback status is logged once, a repeated status is not
        warning_bits = Status.INPUT_INVALID | Status.NO_FEASIBLE | Status.MODEL_ERROR
        changes = [b for a, b in itertools.pairwise(statuses) if b != a and b & warning_bits]
        assert len(warnings) == len(changes)
    finally:
        inst.free()


@pytest.mark.parametrize("version", VERSIONS)
def test_calls_out_of_order_or_on_unknown_variables_are_errors(coarse, version, tmp_path):
    config, _, fmus = coarse
    step_s = config.simulation.time_step_s
    inst = _instance(fmus["dp1", version], tmp_path)
    try:
        with pytest.raises(FMICallException):  # an output is not an input
            if inst.fmi3:
                inst.slave.setFloat64([inst.vr["motor_force_N"]], [1.0])
            else:
                inst.slave.setReal([inst.vr["motor_force_N"]], [1.0])
        assert any("value reference 5" in text for text in _errors(inst))
        inst.reset()
        inst.slave.terminate()
        assert inst.do_step(0.0, step_s) == 3
        assert inst.outputs()[2] & STEP_REFUSED_BIT
        assert any(
            "fmi3DoStep: not allowed in Terminated" in text
            or "fmi2DoStep: not allowed in Terminated" in text
            for text in _errors(inst)
        )
        inst.reset()
        inst.slave.terminate()
        with pytest.raises(FMICallException):  # no inputs after the end
            inst.set_inputs(60.0, 12.0, 14.0, True)
    finally:
        inst.free()


@pytest.mark.parametrize("version", VERSIONS)
def test_a_wrong_instantiation_token_is_refused_and_logged(coarse, version, tmp_path):
    _, _, fmus = coarse
    fmu = fmus["dp1", version]
    wrong = FmuInstance(fmu, _unzipped(fmu, tmp_path), guid="{00000000-0000-0000-0000-0000}")
    with pytest.raises(Exception, match=r"[Ff]ailed to instantiate"):
        wrong.instantiate()
    assert any("GUID" in text or "token" in text for text in _errors(wrong))
    wrong.slave.freeLibrary()


# --- many instances in one process ------------------------------------------------------


def _fuzz_inputs(rng: np.random.Generator) -> tuple[float, float, float, bool]:
    specials = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 0.0]

    def value(low: float, high: float) -> float:
        return float(rng.choice(specials)) if rng.random() < 0.15 else float(rng.uniform(low, high))

    return value(-10.0, 2100.0), value(-2.0, 45.0), value(-2.0, 45.0), bool(rng.random() < 0.9)


@pytest.mark.parametrize("version", VERSIONS)
def test_200_instances_in_one_process_are_independent(coarse, version, tmp_path):
    config, generated, fmus = coarse
    step_s = config.simulation.time_step_s
    exported = ExportedC(generated)
    rng = np.random.default_rng(2024)
    n_instances, n_steps = 200, 12
    instances = [_instance(fmus["dp2", version], tmp_path, f"i{i}") for i in range(n_instances)]
    references = [exported.step_function("dp2") for _ in range(n_instances)]
    try:
        for k in range(n_steps):  # interleaved: instance 0, 1, ... at each step
            for inst, reference in zip(instances, references, strict=True):
                inputs = _fuzz_inputs(rng)
                status, out = inst.step(inputs, k * step_s, step_s)
                assert status == 0
                assert out == reference.step(*inputs[:3], int(inputs[3]))
                assert math.isfinite(out[0]) and math.isfinite(out[1]) and out[1] >= 0.0
    finally:
        for inst in instances:
            inst.free()


# --- the sources build for the target ---------------------------------------------------


@pytest.mark.parametrize("version", VERSIONS)
def test_fmu_sources_cross_build_for_powerpc_750(coarse, version, tmp_path):
    if shutil.which(PPC_CC) is None:
        pytest.skip(f"{PPC_CC} not installed: run scripts/setup.sh")
    _, _, fmus = coarse
    for policy in ("dp1", "dp2"):
        folder = tmp_path / policy
        with zipfile.ZipFile(fmus[policy, version]) as zf:
            names = [n for n in zf.namelist() if n.startswith("sources/")]
            zf.extractall(folder, members=names)
        c_files = sorted(str(p) for p in (folder / "sources").glob("*.c"))
        out = folder / "fmu-ppc.so"
        cmd = [PPC_CC, "-mcpu=750", *BINARY_CFLAGS, f"-I{fmi_headers_dir()}", "-o", str(out)]
        done = subprocess.run([*cmd, *c_files, *BINARY_LDFLAGS], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        header = out.read_bytes()[:20]
        assert header[:4] == b"\x7fELF" and header[18:20] == b"\x00\x14"  # EM_PPC, big-endian


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_fmpy_rebuilds_the_binary_from_the_fmu_sources(coarse, version, tmp_path):
    """An importer that compiles sources (FMPy's CMake build) gets a working binary."""
    if shutil.which("cmake") is None:
        pytest.skip("cmake not installed")
    from fmpy.build import build_platform_binary

    config, generated, fmus = coarse
    fmu = fmus["dp2", version]
    unzip_dir = (tmp_path / "fmu").resolve()
    fmpy.extract(str(fmu), str(unzip_dir))
    (shipped,) = (unzip_dir / "binaries").rglob("*.so")
    shipped.unlink()
    (tmp_path / "build").mkdir()
    build_platform_binary(unzip_dir, build_dir=tmp_path / "build")
    assert shipped.is_file()
    reference = ExportedC(generated).step_function("dp2")
    inst = FmuInstance(fmu, unzip_dir).instantiate()
    try:
        for k, inputs in enumerate([(60.0, 12.0, 14.0, True), (55.0, 13.0, 12.5, True)]):
            step_s = config.simulation.time_step_s
            status, out = inst.step(inputs, k * step_s, step_s)
            assert status == 0 and out == reference.step(*inputs[:3], 1)
    finally:
        inst.free()
