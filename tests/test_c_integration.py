"""The exported C in other people's builds: two prefixes in one program, a CMake package,
C++ callers (extern "C")."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from coarse_config import COARSE

from ecoacc_codegen.cli.export_cmd import main as export_main
from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.export import exporter
from ecoacc_codegen.verify.checks import export_checked

CALLER = """#include <stdio.h>
#include "{a}_dp1.h"
#include "{b}_dp2.h"
int main(void)
{{
    {a}_dp1_state_t one;
    {b}_dp2_state_t two;
    const {a}_input_t in1 = {{60.0, 10.0, 12.0, 1u}};
    const {b}_input_t in2 = {{60.0, 10.0, 12.0, 1u}};
    {a}_output_t out1;
    {b}_output_t out2;
    {a}_dp1_init(&one);
    {b}_dp2_init(&two);
    {a}_dp1_step(&one, &in1, &out1);
    {b}_dp2_step(&two, &in2, &out2);
    printf("%.17g %.17g %.17g %.17g\\n", out1.motor_force_N, out1.brake_force_N,
           out2.motor_force_N, out2.brake_force_N);
    return 0;
}}
"""


def _require(*tools: str) -> None:
    for tool in tools:
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed (scripts/setup.sh installs it)")


def _run(cmd: list[str], cwd: Path | None = None) -> str:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(cmd)}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, Path]:
    """The coarse config's DP-I and DP-II exported twice, as ``alpha`` and ``beta``."""
    root = tmp_path_factory.mktemp("prefixed")
    config = config_from_mapping(COARSE)
    out = {}
    for prefix in ("alpha", "beta"):
        request = exporter.ExportRequest(
            policies=("dp1", "dp2"),
            closed_loop=False,
            explicit=True,
            table_grid=None,
            prefix=prefix,
        )
        export_checked(config, root / "artifacts", root / prefix, request, progress=lambda _: None)
        out[prefix] = root / prefix
    return out


def _library(export: Path, build: Path) -> Path:
    _run(["make", "-s", "-C", str(export), f"BUILD={build}", "all"])
    (library,) = build.glob("lib*.a")
    return library


def _global_symbols(library: Path) -> set[str]:
    out = _run(["nm", "-g", "--defined-only", str(library)])
    return {line.split()[2] for line in out.splitlines() if len(line.split()) == 3}


def test_two_prefixes_link_into_one_program_without_a_clash(exports, tmp_path):
    _require("gcc", "make", "nm")
    alpha = _library(exports["alpha"], tmp_path / "a")
    beta = _library(exports["beta"], tmp_path / "b")
    a_symbols, b_symbols = _global_symbols(alpha), _global_symbols(beta)
    assert a_symbols and not a_symbols & b_symbols
    assert all(s.startswith("alpha_") for s in a_symbols)
    assert all(s.startswith("beta_") for s in b_symbols)
    source = tmp_path / "two.c"
    source.write_text(CALLER.format(a="alpha", b="beta"))
    exe = tmp_path / "two"
    flags = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror"]
    includes = [f"-I{exports['alpha']}", f"-I{exports['beta']}"]
    _run(["gcc", *flags, *includes, str(source), str(alpha), str(beta), "-lm", "-o", str(exe)])
    values = [float(x) for x in _run([str(exe)]).split()]
    assert len(values) == 4 and all(abs(v) < 1e5 for v in values)
    text = "".join(p.read_text() for p in exports["alpha"].rglob("*.[ch]"))
    assert "ecoacc_" not in text.replace("ecoacc_codegen", "") and "ECOACC_" not in text


#: a default-prefix symbol, macro or library name (the toolkit's name ecoacc_codegen is none)
DEFAULT_SYMBOL = re.compile(r"\becoacc_(?!codegen)|\bECOACC_|\blibecoacc\b")


def test_no_default_prefix_symbol_is_left_in_a_prefixed_export(exports):
    """Every file but the manifest (which names the templates): C, the CAN code cantools
    wrote, the Makefile, the CMake package, the README."""
    files = [p for p in exports["alpha"].rglob("*") if p.is_file() and p.name != "manifest.json"]
    assert any(p.name == "alpha_can.h" for p in files) and any(p.name == "README.md" for p in files)
    left = {
        f"{p.relative_to(exports['alpha'])}:{n}": line
        for p in files
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if DEFAULT_SYMBOL.search(line)
    }
    assert not left


def test_headers_are_callable_from_cpp(exports, tmp_path):
    _require("g++", "make")
    alpha = _library(exports["alpha"], tmp_path / "a")
    headers = sorted(p.name for p in exports["alpha"].glob("*.h"))
    source = tmp_path / "caller.cpp"
    includes = "".join(f'#include "{h}"\n' for h in headers)
    source.write_text(
        includes + "int main() { alpha_dp1_state_t s; alpha_dp1_init(&s); alpha_input_t in = "
        "{60.0, 10.0, 12.0, 1u}; alpha_output_t out; alpha_dp1_step(&s, &in, &out); "
        "return out.motor_force_N == out.motor_force_N ? 0 : 1; }\n"
    )
    exe = tmp_path / "caller"
    _run(["g++", "-Wall", f"-I{exports['alpha']}", str(source), str(alpha), "-lm", "-o", str(exe)])
    _run([str(exe)])


def test_the_cmake_package_installs_and_is_found_by_a_consumer(exports, tmp_path):
    _require("cmake", "gcc")
    build, prefix = tmp_path / "build", tmp_path / "install"
    _run(
        ["cmake", "-S", str(exports["alpha"]), "-B", str(build), f"-DCMAKE_INSTALL_PREFIX={prefix}"]
    )
    _run(["cmake", "--build", str(build)])
    _run(["cmake", "--install", str(build)])
    assert (prefix / "lib" / "cmake" / "alpha" / "alphaConfig.cmake").is_file()
    assert (prefix / "include" / "alpha" / "alpha_dp1.h").is_file()
    consumer = tmp_path / "consumer"
    consumer.mkdir()
    (consumer / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.16)\nproject(consumer C)\n"
        "find_package(alpha 0 REQUIRED)\nadd_executable(app main.c)\n"
        "target_link_libraries(app PRIVATE alpha::alpha)\n"
    )
    (consumer / "main.c").write_text(
        CALLER.format(a="alpha", b="alpha").replace(
            '#include "alpha_dp2.h"\n', '#include "alpha_dp2.h"\n'
        )
    )
    _run(["cmake", "-S", str(consumer), "-B", str(consumer / "b"), f"-DCMAKE_PREFIX_PATH={prefix}"])
    _run(["cmake", "--build", str(consumer / "b")])
    values = [float(x) for x in _run([str(consumer / "b" / "app")]).split()]
    assert len(values) == 4


@pytest.mark.parametrize("bad", ["Alpha", "9lives", "a-b", "ecu", "static", "x_", "a" * 25])
def test_a_bad_prefix_is_one_error_line(bad, capsys):
    assert export_main(["--prefix", bad, "--out", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--prefix must be a lower-case C identifier" in err
