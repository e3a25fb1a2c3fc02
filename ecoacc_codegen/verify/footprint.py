"""Footprint of an exported folder: ROM, RAM, worst-case stack and instructions per call.

For every step function and network in ``manifest.json``:

- ROM: ``.text*`` + ``.rodata*`` of the object files it links (the closure of its
  undefined symbols over the exported objects) and ``.data.rel.ro*`` (const data holding
  addresses, such as the tables' and layers' descriptors: read-only, in ``.data.rel.ro``
  only because the compiler builds position-independent code), RAM: their other
  ``.data*`` + ``.bss*`` plus the caller-owned state struct;
- worst-case stack: the deepest path of the call graph from the entry point, with
  gcc's ``-fcallgraph-info=su`` frame sizes (library functions such as ``exp`` are
  outside the exported code and listed, not counted);
- instructions per call: ``valgrind --tool=callgrind`` on the export's harness, only
  inside the entry point (``--toggle-collect``), one dump per call (``--dump-after``),
  so the maximum over the inputs is a measured per-call figure, not an average.

Everything is built with the export's own flags at ``-O2``, for the host (x86-64) and,
with ``target=PPC750``, for the PowerPC 750 of the MicroAutoBox II class (cross gcc, its
binutils): ROM and worst-case stack are measured on the PowerPC objects; instructions per
call on the host (callgrind), so the footprint's PowerPC time is an estimate from those.
:func:`ppc750_instructions` counts them on the PowerPC build itself, under qemu-ppc (one
translation block per instruction, each logged: ``-singlestep -d exec,nochain``), from the
entry point's first instruction to the harness's ``main`` again; slow (a few million
instructions a second), so for a sample of inputs (``benchmarks/ppc_step.py``).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EcoAccError
from ..export.cflags import CFLAGS
from ..export.components import export_prefix, step_policies
from ..export.onnx_c import load_network
from ..model import build_models
from .golden import SEED, find_onnx, policy_inputs

#: PowerPC 750GL of a MicroAutoBox II; the time estimate assumes this many instructions per
#: cycle (a 2-issue in-order core: about 1 on such branchy floating-point code)
PPC750_CLOCK_HZ = 900e6
PPC750_INSTRUCTIONS_PER_CYCLE = 1.0


@dataclass(frozen=True)
class Target:
    """A compiler and its binutils: the host, or a cross toolchain with its CPU flags."""

    name: str
    cc: str
    flags: tuple[str, ...] = ()
    tool_prefix: str = ""  # nm and size of this target: <prefix>nm, <prefix>size

    def tool(self, name: str) -> str:
        return f"{self.tool_prefix}{name}"


HOST = Target("x86-64", "gcc")
PPC750 = Target("ppc750", "powerpc-linux-gnu-gcc", ("-mcpu=750",), "powerpc-linux-gnu-")
#: qemu-ppc logging every executed instruction (one per translation block, none chained) as a
#: line ``Trace ...: ... [...] SYMBOL`` on stderr
QEMU_PPC_TRACE = ("qemu-ppc", "-singlestep", "-d", "exec,nochain", "-D", "/dev/stderr")


def ppc750_microseconds(instructions: float) -> float:
    """The time of ``instructions`` on the PowerPC 750 at PPC750_INSTRUCTIONS_PER_CYCLE."""
    return instructions / PPC750_INSTRUCTIONS_PER_CYCLE / PPC750_CLOCK_HZ * 1e6


@dataclass
class Footprint:
    """What one entry point costs on the target."""

    name: str  # policy (dp1, ...) or network (net_adp_value, ...)
    entry: str  # C function
    rom_bytes: int
    ram_bytes: int  # static data (.data + .bss); the exported code has none that changes
    state_bytes: int  # caller-owned state struct (0 for networks)
    stack_bytes: int  # worst-case call path in the exported code
    stack_path: list[str]
    external_calls: list[str]  # library functions on the call graph (not in stack_bytes)
    instructions: list[int] = field(default_factory=list)  # one per measured call
    macs: int | None = None  # networks: multiply-accumulates per inference

    @property
    def instructions_max(self) -> int:
        return max(self.instructions) if self.instructions else 0

    @property
    def instructions_mean(self) -> float:
        return sum(self.instructions) / len(self.instructions) if self.instructions else 0.0

    @property
    def ppc750_estimate_us(self) -> float:
        """Worst measured call at PPC750_CLOCK_HZ (an estimate: x86 instruction counts)."""
        return ppc750_microseconds(self.instructions_max)

    def as_dict(self) -> dict:
        return {
            "entry": self.entry,
            "rom_bytes": self.rom_bytes,
            "ram_bytes": self.ram_bytes,
            "state_bytes": self.state_bytes,
            "stack_bytes": self.stack_bytes,
            "stack_path": self.stack_path,
            "external_calls": self.external_calls,
            "calls_measured": len(self.instructions),
            "instructions_max": self.instructions_max,
            "instructions_mean": round(self.instructions_mean, 1),
            "macs": self.macs,
            "ppc750_estimate_us": round(self.ppc750_estimate_us, 1),
        }


def measure_footprint(
    generated: Path,
    step_inputs: Sequence[Sequence[float]],
    network_inputs: dict[str, Sequence[Sequence[float]]] | None = None,
    callgrind: bool = True,
    target: Target = HOST,
) -> list[Footprint]:
    """Footprints of every step function and network of an exported folder (instructions
    per call only for the host target)."""
    generated = Path(generated)
    manifest = json.loads((generated / "manifest.json").read_text())
    prefix = export_prefix(manifest)
    policies = [*step_policies(manifest)]
    callgrind = callgrind and target == HOST
    tools = [target.cc, target.tool("nm"), target.tool("size")]
    for tool in tools + (["valgrind"] if callgrind else []):
        if shutil.which(tool) is None:
            raise EcoAccError(f"footprint: {tool} not found (scripts/setup.sh installs it)")
    with tempfile.TemporaryDirectory(prefix="ecoacc-footprint-") as tmp:
        build = Path(tmp)
        objects = _compile(generated, build, target)
        symbols = {obj: _symbols(obj, target) for obj in objects}
        graph, frames = _call_graph(build.glob("*.ci"))
        harness = _link_harness(generated, build, objects, target) if callgrind else None
        states = _state_sizes(generated, build, policies, prefix) if target == HOST else {}
        results = []
        for name, entry in _entry_points(manifest):
            closure = _object_closure(entry, symbols)
            rom, ram = _section_bytes(closure, target)
            stack, path, external = _worst_stack(entry, graph, frames)
            fp = Footprint(name, entry, rom, ram, states.get(name, 0), stack, path, external)
            if name.startswith("net_"):
                fp.macs = int(manifest["components"][name].get("macs", 0)) or None
            if harness is not None:
                lines = _harness_lines(name, name in policies, step_inputs, network_inputs)
                fp.instructions = _instructions_per_call(harness, entry, lines, build)
            results.append(fp)
    return results


#: The targets whose ROM and worst-case stack the export records (manifest.json).
TARGETS = (HOST, PPC750)


def target_footprints(generated: Path) -> dict[str, Any]:
    """ROM, static RAM and worst-case stack of every entry point on every target whose
    compiler is installed (with that compiler's version); no instruction counts."""
    out: dict[str, Any] = {}
    for target in TARGETS:
        if shutil.which(target.cc) is None:
            out[target.name] = {"not_measured": f"{target.cc} not found"}
            continue
        entries = {
            fp.name: {
                "rom_bytes": fp.rom_bytes,
                "ram_bytes": fp.ram_bytes,
                "stack_bytes": fp.stack_bytes,
            }
            for fp in measure_footprint(generated, [], callgrind=False, target=target)
        }
        out[target.name] = {"compiler": _compiler_version(target), "entries": entries}
    return out


def footprint_report(
    generated: Path,
    step_inputs: Sequence[Sequence[float]],
    network_inputs: dict[str, Sequence[Sequence[float]]] | None = None,
) -> tuple[list[Footprint], dict[str, dict[str, Any]]]:
    """The host footprints (instructions per call included) and, per entry point, their
    JSON with the PowerPC 750's ROM, static RAM and worst-case stack beside them."""
    host = measure_footprint(generated, step_inputs, network_inputs)
    data = {fp.name: fp.as_dict() for fp in host}
    if shutil.which(PPC750.cc) is not None:
        for fp in measure_footprint(generated, [], callgrind=False, target=PPC750):
            data[fp.name]["ppc750"] = {
                "rom_bytes": fp.rom_bytes,
                "ram_bytes": fp.ram_bytes,
                "stack_bytes": fp.stack_bytes,
                "compiler": _compiler_version(PPC750),
            }
    return host, data


def ppc750_instructions(
    generated: Path,
    step_inputs: Sequence[Sequence[float]],
    network_inputs: dict[str, Sequence[Sequence[float]]] | None = None,
) -> dict[str, list[int]]:
    """Instructions per call of every step function and network on the PowerPC 750 build
    (static, the export's flags at -O2), counted under qemu-ppc; name -> one count per input."""
    generated = Path(generated)
    manifest = json.loads((generated / "manifest.json").read_text())
    policies = [*step_policies(manifest)]
    for tool in (PPC750.cc, QEMU_PPC_TRACE[0]):
        if shutil.which(tool) is None:
            raise EcoAccError(f"footprint: {tool} not found (scripts/setup.sh installs it)")
    counts: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory(prefix="ecoacc-ppc-") as tmp:
        build = Path(tmp)
        objects = _compile(generated, build, PPC750)
        harness = _link_harness(generated, build, objects, PPC750, static=True)
        for name, entry in _entry_points(manifest):
            lines = _harness_lines(name, name in policies, step_inputs, network_inputs)
            counts[name] = traced_instructions_per_call(harness, entry, lines, build)
    return counts


def traced_instructions_per_call(
    harness: Path, entry: str, lines: list[str], build: Path
) -> list[int]:
    """qemu-ppc's instruction trace of the harness on ``lines``: the instructions from each
    first one in ``entry`` until the harness's ``main`` runs again."""
    if not lines:
        return []
    commands = build / f"{entry}.in"
    commands.write_text("\n".join(lines) + "\n")
    counts: list[int] = []
    inside, count = False, 0
    with commands.open() as stdin:
        run = subprocess.Popen(
            [*QEMU_PPC_TRACE, str(harness)],
            stdin=stdin,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert run.stderr is not None
        for line in run.stderr:
            symbol = line.rsplit(None, 1)[-1] if line.startswith("Trace") else ""
            if inside and symbol == "main":
                counts.append(count)
                inside = False
            elif inside:
                count += 1
            elif symbol == entry:
                inside, count = True, 1
        if run.wait() != 0:
            raise EcoAccError(f"footprint: qemu-ppc {harness.name} failed ({run.returncode})")
    return counts


def _entry_points(manifest: dict) -> list[tuple[str, str]]:
    """(name, C function) of every step function, then every network, of an export."""
    prefix = export_prefix(manifest)
    steps = [(name, f"{prefix}_{name}_step") for name in step_policies(manifest)]
    nets = [(n, f"{prefix}_{n}_infer") for n in manifest["components"] if n.startswith("net_")]
    return steps + nets


def _harness_lines(
    name: str,
    is_policy: bool,
    step_inputs: Sequence[Sequence[float]],
    network_inputs: dict[str, Sequence[Sequence[float]]] | None,
) -> list[str]:
    """The harness's command lines for one entry point: a step from its reset state over
    ``step_inputs``, a network over its own inputs."""
    if is_policy:
        return [f"reset {name}"] + [f"{name} " + _row(r) for r in step_inputs]
    return [f"{name} " + _row(r) for r in (network_inputs or {}).get(name, [])]


def _compiler_version(target: Target) -> str:
    first = _run([target.cc, "--version"]).splitlines()[0]
    return f"{first} {' '.join(target.flags)}".strip()


def _row(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _sources(generated: Path) -> list[Path]:
    return sorted(p for p in generated.glob("*.c") if p.name != "harness.c")


def _compile(generated: Path, build: Path, target: Target) -> list[Path]:
    objects = []
    for source in _sources(generated):
        obj = build / f"{source.stem}.o"
        flags = [*CFLAGS, *target.flags, "-O2", "-fcallgraph-info=su"]
        _run([target.cc, *flags, "-c", str(source), "-o", str(obj)])
        objects.append(obj)
    return objects


def _link_harness(
    generated: Path, build: Path, objects: list[Path], target: Target, static: bool = False
) -> Path:
    exe = build / "harness"
    harness_obj = build / "harness.o"
    flags = [*CFLAGS, *target.flags, "-O2"]
    _run([target.cc, *flags, "-c", str(generated / "harness.c"), "-o", str(harness_obj)])
    link = ["-static"] if static else []
    _run([target.cc, *link, "-o", str(exe), str(harness_obj), *map(str, objects), "-lm"])
    return exe


def _state_sizes(generated: Path, build: Path, policies: list[str], prefix: str) -> dict[str, int]:
    if not policies:
        return {}
    cc = HOST.cc
    lines = ["#include <stdio.h>"]
    lines += [f'#include "{prefix}_{p}.h"' for p in policies]
    lines.append("int main(void)\n{")
    for p in policies:
        lines.append(f'    printf("{p} %lu\\n", (unsigned long)sizeof({prefix}_{p}_state_t));')
    lines += ["    return 0;", "}"]
    source = build / "state_sizes.c"
    source.write_text("\n".join(lines) + "\n")
    exe = build / "state_sizes"
    _run([cc, *CFLAGS, f"-I{generated}", str(source), "-o", str(exe)])
    out = _run([str(exe)])
    return {name: int(size) for name, size in (line.split() for line in out.splitlines())}


def _symbols(obj: Path, target: Target) -> tuple[set[str], set[str]]:
    """(defined, undefined) global symbols of an object file."""
    defined, undefined = set(), set()
    for line in _run([target.tool("nm"), "-P", str(obj)]).splitlines():
        parts = line.split()
        if len(parts) < 2:
            continue
        name, kind = parts[0], parts[1]
        if kind == "U":
            undefined.add(name)
        elif kind.isupper():
            defined.add(name)
    return defined, undefined


def _object_closure(entry: str, symbols: dict[Path, tuple[set[str], set[str]]]) -> list[Path]:
    owner = {name: obj for obj, (defined, _) in symbols.items() for name in defined}
    if entry not in owner:
        raise EcoAccError(f"footprint: {entry} is not defined by the exported objects")
    todo, seen = [owner[entry]], set()
    while todo:
        obj = todo.pop()
        if obj in seen:
            continue
        seen.add(obj)
        todo += [owner[s] for s in symbols[obj][1] if s in owner]
    return sorted(seen)


def _section_bytes(objects: list[Path], target: Target) -> tuple[int, int]:
    rom = ram = 0
    for obj in objects:
        for line in _run([target.tool("size"), "-A", str(obj)]).splitlines():
            parts = line.split()
            if len(parts) < 2 or not parts[1].isdigit():
                continue
            section, size = parts[0], int(parts[1])
            if section.startswith((".text", ".rodata", ".data.rel.ro")):
                rom += size
            elif section.startswith((".data", ".bss")):
                ram += size
    return rom, ram


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
_FRAME = re.compile(r"\\n(\d+) bytes \(([a-z,]+)\)")


def _call_graph(ci_files: Iterable[Path]) -> tuple[dict[str, set[str]], dict[str, int]]:
    """Edges and frame sizes of gcc's -fcallgraph-info files; static functions keep their file."""
    graph: dict[str, set[str]] = {}
    frames: dict[str, int] = {}
    for ci in ci_files:
        for line in ci.read_text().splitlines():
            if m := _NODE.search(line):
                frame = _FRAME.search(m.group(2))
                if frame:
                    if frame.group(2) != "static":
                        raise EcoAccError(f"footprint: {m.group(1)} has a {frame.group(2)} frame")
                    frames[m.group(1)] = int(frame.group(1))
            elif m := _EDGE.search(line):
                graph.setdefault(m.group(1), set()).add(m.group(2))
    return graph, frames


def _worst_stack(
    entry: str, graph: dict[str, set[str]], frames: dict[str, int]
) -> tuple[int, list[str], list[str]]:
    external: set[str] = set()
    memo: dict[str, tuple[int, list[str]]] = {}

    def deepest(node: str, path: tuple[str, ...]) -> tuple[int, list[str]]:
        if node in path:
            raise EcoAccError(f"footprint: recursion through {node}")
        if node in memo:
            return memo[node]
        if node not in frames:
            external.add(node)
            return 0, []
        best = (0, [])
        for callee in sorted(graph.get(node, ())):
            depth, sub = deepest(callee, (*path, node))
            if depth > best[0]:
                best = (depth, sub)
        memo[node] = (frames[node] + best[0], [_short(node), *best[1]])
        return memo[node]

    depth, path = deepest(entry, ())
    return depth, path, sorted(external)


def _short(node: str) -> str:
    return node.rsplit(":", 1)[-1]


def _instructions_per_call(harness: Path, entry: str, lines: list[str], build: Path) -> list[int]:
    if not lines:
        return []
    out_dir = Path(tempfile.mkdtemp(prefix=f"cg-{entry}-", dir=build))
    subprocess.run(
        [
            "valgrind",
            "--tool=callgrind",
            f"--callgrind-out-file={out_dir / 'cg.out'}",
            f"--toggle-collect={entry}",
            f"--dump-after={entry}",
            "--dump-instr=no",
            str(harness),
        ],
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        check=True,
    )
    counts = []
    for dump in sorted(out_dir.glob("cg.out.*"), key=lambda p: int(p.suffix[1:])):
        for line in dump.read_text().splitlines():
            if line.startswith("summary:"):
                counts.append(int(line.split()[1]))
                break
    return counts


def _run(cmd: list[str]) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise EcoAccError(f"footprint: {' '.join(cmd[:2])} failed: {done.stderr.strip()[:300]}")
    return done.stdout


def format_footprint(footprints: list[Footprint]) -> str:
    """A Markdown table, one row per entry point."""
    rows = [
        "| entry | ROM bytes | RAM bytes (static + state) | worst stack bytes | "
        "instr. per call (max / mean, calls) | PPC750 @ 900 MHz, estimate |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for fp in footprints:
        calls = len(fp.instructions)
        instr = f"{fp.instructions_max:,} / {fp.instructions_mean:,.0f} ({calls})" if calls else "-"
        estimate = f"{fp.ppc750_estimate_us:,.0f} us" if calls else "-"
        rows.append(
            f"| `{fp.entry}` | {fp.rom_bytes:,} | {fp.ram_bytes} + {fp.state_bytes} | "
            f"{fp.stack_bytes:,} | {instr} | {estimate} |"
        )
    return "\n".join(rows)


def footprint_inputs(
    generated: Path, config, artifacts: Path
) -> tuple[list[list[float]], dict[str, list[list[float]]]]:
    """The golden data's input vectors (closed loop, random states, bad inputs) for an export."""
    manifest = json.loads((Path(generated) / "manifest.json").read_text())
    rng = np.random.default_rng(SEED)
    rows = policy_inputs(build_models(config), config, rng).tolist()
    networks = {}
    for name, comp in sorted(manifest["components"].items()):
        if name.startswith("net_"):
            net = load_network(find_onnx(comp["source"], config, artifacts), name[4:])
            ranges = list(json.loads(net.metadata["input_ranges"]).values())
            lows, highs = [r[0] for r in ranges], [r[1] for r in ranges]
            networks[name] = rng.uniform(lows, highs, size=(100, net.n_inputs)).tolist()
    return rows, networks
