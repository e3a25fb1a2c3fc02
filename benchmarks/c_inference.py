"""Instructions per inference and per multiply-accumulate of the generated network C.

    .venv/bin/python benchmarks/c_inference.py [--opt -O2]

For every network in generated/ (and a synthetic DDPG-actor-shaped 3 -> 256 -> 256 -> 2
ReLU/Tanh MLP, the issue's reference shape), builds the generated inference and a plain
sequential-sum reference loop (``acc = b[j]; for k: acc += W[j][k] x[k]``) with the same
compiler flags, checks that both give bit-identical outputs, and counts instructions with
``valgrind --tool=callgrind`` (inclusive cost of the inference function over many calls).
Prints a table with the ratio generated / reference in the same run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecoacc_codegen.config import Config  # noqa: E402
from ecoacc_codegen.export.cformat import c_float  # noqa: E402
from ecoacc_codegen.export.components import network_component, runtime_component  # noqa: E402
from ecoacc_codegen.export.onnx_c import CNetwork, load_network  # noqa: E402
from ecoacc_codegen.export.render import environment  # noqa: E402
from ecoacc_codegen.verify.golden import find_onnx  # noqa: E402

CALLS = 200
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-ffp-contract=off"]


def synthetic_actor(path: Path) -> Path:
    """A 3 -> 256 -> 256 -> 2 actor (ReLU, ReLU, Tanh) with random weights, as ONNX."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    sizes = [3, 256, 256, 2]
    inits, nodes, prev = [], [], "x"
    for i, (k, n) in enumerate(itertools.pairwise(sizes)):
        w = (rng.normal(size=(n, k)) / np.sqrt(k)).astype(np.float32)
        inits += [
            numpy_helper.from_array(w, f"w{i}"),
            numpy_helper.from_array(rng.normal(size=n).astype(np.float32) * 0.1, f"b{i}"),
        ]
        nodes.append(helper.make_node("Gemm", [prev, f"w{i}", f"b{i}"], [f"g{i}"], transB=1))
        act = "Tanh" if i == len(sizes) - 2 else "Relu"
        nodes.append(helper.make_node(act, [f"g{i}"], [f"a{i}"]))
        prev = f"a{i}"
    graph = helper.make_graph(
        nodes,
        "actor",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3])],
        [helper.make_tensor_value_info(prev, TensorProto.FLOAT, ["batch", 2])],
        inits,
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def reference_c(net: CNetwork, prefix: str) -> str:
    """The plain loop: weights [N][K] as ONNX stores them, one sequential sum per output."""
    lines = ["#include <math.h>", "#include <stdint.h>", "#include <string.h>"]
    lines += ['#include "ecoacc_runtime_net.h"', ""]  # its sigmoid
    weights = {op.params["w"] for op in net.ops if op.kind == "gemm"}
    for name, values in net.constants.items():
        # ONNX's [N][K] layout for the reference: contiguous along its inner loop
        data = values.T if name in weights else values
        body = ", ".join(c_float(v) for v in data.ravel())
        lines.append(f"static const float R{name}[{values.size}] = {{{body}}};")
    lines.append(f"int32_t {prefix}(const float in[{net.n_inputs}], float out[{net.n_outputs}])")
    lines.append("{")
    for b in net.buffers.values():
        if b.name != net.input_name:
            ctype = "int32_t" if b.kind == "index" else "float"
            lines.append(f"    {ctype} {b.name}[{b.size}];")
    lines.append("    int32_t i, k;")
    for op in net.ops:
        src = op.inputs[0]
        if op.kind == "gemm":
            w, b, kk, n = f"R{op.params['w']}", f"R{op.params['b']}", op.params["k"], op.size
            lines += [
                f"    for (i = 0; i < {n}; ++i) {{",
                f"        float acc = {b}[i];",
                f"        for (k = 0; k < {kk}; ++k) {{",
                f"            acc = acc + {w}[i * {kk} + k] * {src}[k];",
                "        }",
                f"        {op.out}[i] = acc;",
                "    }",
            ]
        elif op.kind == "relu":
            relu = f"{src}[i] > 0.0f ? {src}[i] : 0.0f"
            lines.append(f"    for (i = 0; i < {op.size}; ++i) {op.out}[i] = {relu};")
        elif op.kind == "tanh":
            tanh = f"(float)tanh((double){src}[i])"
            lines.append(f"    for (i = 0; i < {op.size}; ++i) {op.out}[i] = {tanh};")
        elif op.kind == "sigmoid":  # the runtime's sigmoid
            lines.append(f"    ecoacc_sigmoid({src}, {op.size}, {op.out});")
        elif op.kind in ("mul", "add"):
            sym, other = ("*" if op.kind == "mul" else "+"), op.inputs[1]
            loop = f"for (i = 0; i < {op.size}; ++i)"
            lines.append(f"    {loop} {op.out}[i] = {src}[i] {sym} {other}[i];")
        elif op.kind in ("mul_const", "add_const"):
            sym, c = ("*" if op.kind == "mul_const" else "+"), f"R{op.params['c']}"
            loop = f"for (i = 0; i < {op.size}; ++i)"
            lines.append(f"    {loop} {op.out}[i] = {src}[i] {sym} {c}[i];")
        elif op.kind == "argmax":  # the first largest, as the generated code
            lines += [
                f"    {op.out}[0] = 0;",
                f"    for (i = 1; i < {op.params['n']}; ++i)",
                f"        if ({src}[i] > {src}[{op.out}[0]]) {op.out}[0] = i;",
            ]
        elif op.kind == "gather":
            lines.append(f"    {op.out}[0] = R{op.params['table']}[{src}[0]];")
        else:
            raise SystemExit(f"reference loop: op {op.kind} not in the benchmark's reference")
    lines.append(f"    for (i = 0; i < {net.n_outputs}; ++i) out[i] = {net.output_name}[i];")
    lines += ["    (void)k;", "    return 0;", "}", ""]
    return "\n".join(lines)


HARNESS = """
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
int32_t {gen}(const float *in, float *out);
int32_t {ref}(const float *in, float *out);
int main(int argc, char **argv)
{{
    float x[{n_in}], a[{n_out}], b[{n_out}];
    int calls = atoi(argv[1]), which = atoi(argv[2]), c, i;
    unsigned seed = 12345u;
    long mismatches = 0;
    for (c = 0; c < calls; ++c) {{
        for (i = 0; i < {n_in}; ++i) {{
            seed = seed * 1103515245u + 12345u;
            x[i] = (float)((seed >> 8) & 0xFFFF) / 6553.6f - 5.0f;
        }}
        if (which != 2) {gen}(x, a);
        if (which != 1) {ref}(x, b);
        if (which == 0) for (i = 0; i < {n_out}; ++i) mismatches += a[i] != b[i];
    }}
    printf("%ld\\n", mismatches);
    return 0;
}}
"""


def build(folder: Path, net: CNetwork, onnx_path: Path, opt: str) -> tuple[Path, str, str]:
    comp = network_component(environment(), net, onnx_path, "benchmark")
    runtime = runtime_component(environment(), tables=False, networks=True)
    for name, rendered in {**comp.files, **runtime.files}.items():
        (folder / name).write_text(rendered.text)
    gen = f"ecoacc_net_{net.name}_infer"
    ref = f"reference_{net.name}_infer"
    (folder / "reference.c").write_text(reference_c(net, ref))
    (folder / "main.c").write_text(
        HARNESS.format(gen=gen, ref=ref, n_in=net.n_inputs, n_out=net.n_outputs)
    )
    exe = folder / "bench"
    sources = [folder / "main.c", folder / "reference.c", folder / f"ecoacc_net_{net.name}.c"]
    sources.append(folder / "ecoacc_runtime_net.c")
    subprocess.run(
        ["gcc", *CFLAGS, "-Wno-unused-parameter", opt, "-o", str(exe), *map(str, sources), "-lm"],
        check=True,
    )
    return exe, gen, ref


def inclusive_instructions(exe: Path, which: int, function: str, calls: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cg.out"
        subprocess.run(
            [
                "valgrind",
                "--tool=callgrind",
                f"--callgrind-out-file={out}",
                str(exe),
                str(calls),
                str(which),
            ],
            check=True,
            capture_output=True,
        )
        report = subprocess.run(
            ["callgrind_annotate", "--inclusive=yes", str(out)],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    for line in report.splitlines():
        if re.search(rf"\b{function}\b", line):
            return float(line.split()[0].replace(",", "")) / calls
    raise SystemExit(f"{function} not found in the callgrind report")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--opt", default="-O2")
    parser.add_argument("--generated", default=str(ROOT / "generated"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = [(synthetic_actor(tmp / "actor.onnx"), "actor_3x256x256x2")]
        manifest = json.loads((Path(args.generated) / "manifest.json").read_text())
        for name, comp in sorted(manifest["components"].items()):
            if name.startswith("net_"):
                models.append((find_onnx(comp["source"], Config(), ROOT / "artifacts"), name[4:]))
        print(f"gcc {args.opt} {' '.join(CFLAGS[-1:])}, {CALLS} calls, callgrind inclusive Ir")
        print(
            f"{'network':24} {'MACs':>7} {'generated':>10} {'per MAC':>8} "
            f"{'reference':>10} {'per MAC':>8} {'ratio':>6} {'bit-identical':>13}"
        )
        for path, name in models:
            net = load_network(path, name)
            folder = tmp / name
            folder.mkdir()
            exe, gen, ref = build(folder, net, path, args.opt)
            mismatches = int(
                subprocess.run(
                    [str(exe), "50", "0"], capture_output=True, text=True, check=True
                ).stdout
            )
            g = inclusive_instructions(exe, 1, gen, CALLS)
            r = inclusive_instructions(exe, 2, ref, CALLS)
            print(
                f"{name:24} {net.macs:7d} {g:10.0f} {g / net.macs:8.3f} {r:10.0f} "
                f"{r / net.macs:8.3f} {g / r:6.2f} {'yes' if mismatches == 0 else 'NO'}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
