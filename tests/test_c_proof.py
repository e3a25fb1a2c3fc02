"""Proof of the exported C (generated/): static analysis, fuzzing, footprint.

- ``make check``: cppcheck with the MISRA C:2012 addon and clang's static analyser;
  every finding left is justified in generated/cppcheck-suppressions.txt.
- libFuzzer targets (ASan + UBSan) of every step function and network, each for
  ECOACC_FUZZ_SECONDS (default 10) seconds, and of the ECU's receive path (any CAN frame
  in any order through ecu/ecu_rx.c) for ECOACC_FUZZ_RX_SECONDS (default 30): 0 crashes,
  0 sanitizer reports, 0 hangs, 0 outputs out of limits (the targets abort on any). A
  longer run: scripts/fuzz.sh SECONDS.
- the footprint report: worst-case stack of every step function within 4 KiB.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
from c_harness import GENERATED, GOLDEN, ROOT, have
from onnx import numpy_helper

from ecoacc_codegen.config import load_config
from ecoacc_codegen.export.components import network_component, step_policies
from ecoacc_codegen.export.onnx_c import load_network
from ecoacc_codegen.export.render import environment
from ecoacc_codegen.verify.footprint import measure_footprint, traced_instructions_per_call
from ecoacc_codegen.verify.golden import find_onnx

FUZZ_SECONDS = int(os.environ.get("ECOACC_FUZZ_SECONDS", "10"))
RX_FUZZ_SECONDS = int(os.environ.get("ECOACC_FUZZ_RX_SECONDS", "30"))
RX_TARGET = "fuzz_ecu_rx"  # the ECU's receive path
STACK_LIMIT_BYTES = 4096
MANIFEST = json.loads((GENERATED / "manifest.json").read_text())
FUZZ_TARGETS = sorted(
    name.removeprefix("fuzz/").removesuffix(".c")
    for name in MANIFEST["files"]
    if name.startswith("fuzz/")
)


def _require(*tools: str) -> None:
    missing = [t for t in tools if not have(t)]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed: run scripts/setup.sh")


def _make(target: str, **variables: str) -> subprocess.CompletedProcess:
    args = [f"{k}={v}" for k, v in variables.items()]
    return subprocess.run(
        ["make", "-s", "-j2", "-C", str(GENERATED), target, *args], capture_output=True, text=True
    )


def test_every_step_function_network_and_the_receive_path_has_a_fuzz_target():
    policies = [n for n, c in MANIFEST["components"].items() if c["role"].startswith("controller")]
    networks = [n for n in MANIFEST["components"] if n.startswith("net_")]
    assert "ecu/ecu_rx.c" in MANIFEST["files"]
    assert sorted([f"fuzz_{p}" for p in policies + networks] + [RX_TARGET]) == FUZZ_TARGETS


def _narrowed_onnx(path: Path, out: Path, hidden: int) -> Path:
    """The same graph with every hidden layer cut to ``hidden`` units (same operators, same
    output decoding): what the network template renders, at a fraction of the weights."""
    model = onnx.load(str(path))
    sizes = {int(d) for t in model.graph.initializer for d in t.dims}
    wide = {n for n in sizes if n > hidden}
    for tensor in model.graph.initializer:
        values = numpy_helper.to_array(tensor)
        narrowed = values[
            tuple(slice(0, hidden) if n in wide else slice(None) for n in values.shape)
        ]
        tensor.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(narrowed), tensor.name))
    onnx.save(model, str(out))
    return out


@pytest.mark.slow
def test_static_analysis_has_no_unjustified_findings(tmp_path):
    """``make check`` on generated/, with the DDPG network narrowed to 16 hidden units.

    cppcheck 2.10 spends about 15 minutes in its value flow on the 67,000 weights of the
    shipped DDPG actor (``make check`` on the export itself takes that long); the narrowed
    network is rendered by the same template from the same graph, so it has the same code,
    and the other networks are checked as exported.
    """
    _require("cppcheck", "clang")
    folder = tmp_path / "generated"
    shutil.copytree(GENERATED, folder)
    source = MANIFEST["components"]["net_ddpg"]["source"]
    onnx_path = find_onnx(source, load_config(), ROOT / "artifacts")
    narrow = _narrowed_onnx(onnx_path, tmp_path / onnx_path.name, hidden=16)
    net = load_network(narrow, "ddpg")
    component = network_component(environment(), net, narrow, "DDPG actor, narrowed")
    assert set(component.files) == {"ecoacc_net_ddpg.c", "ecoacc_net_ddpg.h"}
    for name, rendered in component.files.items():
        (folder / name).write_text(rendered.text, encoding="utf-8")
    result = subprocess.run(
        ["make", "-s", "-j2", "-C", str(folder), "check", f"BUILD={tmp_path / 'build'}"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "static analysis: no findings" in result.stdout


@pytest.mark.slow
def test_static_analysis_reports_a_real_defect(tmp_path):
    """The check is live: the same flags find a null dereference and a MISRA violation."""
    _require("cppcheck", "clang")
    bad = tmp_path / "bad.c"
    bad.write_text(
        "int f(int *p);\nint f(int *p)\n{\n    if (p == 0) {\n    }\n    return *p;\n}\n"
    )
    analyser = subprocess.run(
        [
            "clang",
            "--analyze",
            "--analyzer-output",
            "text",
            "-Xclang",
            "-analyzer-werror",
            str(bad),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert analyser.returncode != 0 and "NullDereference" in analyser.stderr
    misra = subprocess.run(
        ["cppcheck", "--addon=misra", "--quiet", "--error-exitcode=1", str(bad)],
        capture_output=True,
        text=True,
    )
    assert misra.returncode != 0 and "misra" in misra.stderr


@pytest.fixture(scope="module")
def fuzz_build(tmp_path_factory):
    _require("clang", "make")
    folder = tmp_path_factory.mktemp("fuzz")
    result = _make("fuzz", FUZZ_BUILD=str(folder))
    assert result.returncode == 0, result.stdout + result.stderr
    return folder


@pytest.mark.slow
@pytest.mark.parametrize("target", FUZZ_TARGETS)
def test_fuzz_target_runs_clean(fuzz_build, target, tmp_path):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    seconds = RX_FUZZ_SECONDS if target == RX_TARGET else FUZZ_SECONDS
    result = subprocess.run(
        [
            str(fuzz_build / target),
            f"-max_total_time={seconds}",
            "-timeout=10",  # one input running longer is a hang, reported as a crash
            "-print_final_stats=1",
            "-seed=1",
            f"-artifact_prefix={tmp_path}/",  # a crash's input goes here, not into the cwd
            str(corpus),
        ],
        capture_output=True,
        text=True,
        timeout=seconds * 3 + 60,
        cwd=tmp_path,
    )
    log = result.stderr
    assert result.returncode == 0, log[-3000:]
    assert "ERROR:" not in log and "runtime error" not in log, log[-3000:]
    runs = int(re.search(r"stat::number_of_executed_units:\s+(\d+)", log).group(1))
    rate = int(re.search(r"stat::average_exec_per_sec:\s+(\d+)", log).group(1))
    print(f"{target}: {runs} executions in {seconds} s ({rate}/s), 0 crashes")
    assert runs > 0


@pytest.mark.slow
def test_footprint_of_every_entry_point(tmp_path):
    _require("gcc", "nm", "size", "valgrind")
    rows = json.loads((GOLDEN / "dp1.json").read_text())["inputs"][::20]
    rows = [[float(v) for v in r] for r in rows]  # "nan"/"inf" strings as floats
    footprints = {fp.name: fp for fp in measure_footprint(GENERATED, rows)}
    policies = step_policies(MANIFEST)
    assert set(policies) <= set(footprints)
    for name in policies:
        fp = footprints[name]
        assert fp.stack_bytes <= STACK_LIMIT_BYTES, (name, fp.stack_bytes, fp.stack_path)
        assert fp.stack_path[0] == f"ecoacc_{name}_step"
        assert len(fp.instructions) == len(rows) and min(fp.instructions) > 0
        assert fp.ram_bytes == 0  # no mutable globals: all state is the caller's
    tables = MANIFEST["value_table"], MANIFEST["dp1_expected_table"]
    for kind, table in zip(("dp2", "dp1"), tables, strict=True):
        if table and kind in footprints:  # each step function links its own table
            assert footprints[kind].rom_bytes > table["rom_bytes"]


def test_powerpc_instruction_trace_counts_each_call_alone(tmp_path):
    """qemu-ppc's trace, cut at the entry point and at main: a loop of n iterations counts
    a fixed cost plus n times the loop body, nothing of the harness around the calls."""
    _require("powerpc-linux-gnu-gcc", "qemu-ppc")
    source = tmp_path / "loop.c"
    source.write_text(
        "#include <stdio.h>\n"
        "volatile int sink;\n"
        "__attribute__((noinline)) void work(int n) { int i; for (i = 0; i < n; ++i) sink += i; }\n"
        'int main(void) { int n; while (scanf("%d", &n) == 1) { work(n); printf("%d\\n", n); } '
        "return 0; }\n"
    )
    exe = tmp_path / "loop"
    subprocess.run(
        ["powerpc-linux-gnu-gcc", "-O2", "-mcpu=750", "-static", str(source), "-o", str(exe)],
        check=True,
    )
    lines = ["0", "1000", "2000", "3000", "1000"]
    counts = traced_instructions_per_call(exe, "work", lines, tmp_path)
    assert len(counts) == 5 and 0 < counts[0] < 100
    assert counts[3] - counts[2] == counts[2] - counts[1] > 1000
    assert counts[4] == counts[1]
