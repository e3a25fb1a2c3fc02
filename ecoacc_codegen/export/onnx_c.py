"""ONNX graph -> plain C inference: a walk over the nodes the shipped models use.

Supported (batch 1, float32): Gemm (transA 0, alpha = beta = 1, constant B and C),
Relu, Tanh, Sigmoid, Mul / Add (tensor with tensor or constant), Clip (constant
bounds), ArgMax (axis 1, first index) and Gather (constant table, axis 0).
Anything else, or a shape outside this, is refused by name.

Gemm is emitted input-major: ``acc[j] += x[k] * W[k][j]`` with ``k`` outside.
Each output still sums its products in order ``k = 0 .. K-1`` starting from
the bias, so the result is bit-identical to the plain sequential loop
``acc = b[j]; for k: acc += W[j][k] x[k]`` (without FP contraction), while the
inner loop over ``j`` is contiguous and vectorises without reassociating.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

from ..activations import sigmoid_c, tanh_c
from ..errors import EcoAccError

SUPPORTED_OPS = ("Gemm", "Relu", "Tanh", "Sigmoid", "Mul", "Add", "Clip", "ArgMax", "Gather")


@dataclass
class Tensor:
    """A value in the graph: its C buffer name and element count (batch 1)."""

    name: str
    size: int
    kind: str = "float"  # or "index" (ArgMax output)


@dataclass
class Op:
    """One C statement group: what it computes, from which buffers into which."""

    kind: str
    out: str
    inputs: list[str]
    size: int
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class CNetwork:
    """A network ready for the template: ops, constants and buffer sizes."""

    name: str
    n_inputs: int
    n_outputs: int
    ops: list[Op]
    constants: dict[str, np.ndarray]
    buffers: dict[str, Tensor]
    input_name: str
    output_name: str
    model_hash: str
    macs: int
    metadata: dict[str, str]

    @property
    def weight_bytes(self) -> int:
        return int(sum(a.size * 4 for a in self.constants.values()))


def load_network(path: str | Path, name: str) -> CNetwork:
    """Parse an ONNX file into a :class:`CNetwork`, or refuse it with one clear line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        model = onnx.load_from_string(raw)
        onnx.checker.check_model(model)
    except Exception as exc:  # any failure here means the file is unusable
        raise EcoAccError(f"{path}: not a valid ONNX model: {exc}") from None
    graph = model.graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    inputs = [i for i in graph.input if i.name not in init]
    if len(inputs) != 1 or len(graph.output) != 1:
        raise EcoAccError(f"{path}: exactly one input and one output are supported")
    n_in = _feature_size(path, inputs[0])
    walker = _GraphWalker(path, init)
    walker.uses.update(name for node in graph.node for name in node.input)
    walker.uses.update(o.name for o in graph.output)
    walker.tensors[inputs[0].name] = Tensor("in", n_in)
    for node in graph.node:
        walker.visit(node)
    out_name = graph.output[0].name
    if out_name not in walker.tensors:
        raise EcoAccError(f"{path}: the graph output '{out_name}' is never computed")
    return CNetwork(
        name=name,
        n_inputs=n_in,
        n_outputs=walker.tensors[out_name].size,
        ops=walker.ops,
        constants=walker.constants,
        buffers={t.name: t for t in walker.tensors.values()},
        input_name="in",
        output_name=walker.tensors[out_name].name,
        model_hash=hashlib.sha256(raw).hexdigest(),
        macs=walker.macs,
        metadata={p.key: p.value for p in model.metadata_props},
    )


def _feature_size(path: Path, value_info: Any) -> int:
    dims = value_info.type.tensor_type.shape.dim
    if len(dims) != 2 or not dims[1].dim_value:
        raise EcoAccError(f"{path}: input must have shape [batch, features]")
    return int(dims[1].dim_value)


class _GraphWalker:
    """Turns nodes into :class:`Op` records, tracking buffer sizes and constants."""

    def __init__(self, path: Path, init: dict[str, np.ndarray]) -> None:
        self.path, self.init = path, init
        self.tensors: dict[str, Tensor] = {}
        self.ops: list[Op] = []
        self.constants: dict[str, np.ndarray] = {}
        self.macs = 0
        self.uses: Counter[str] = Counter()  # how many nodes (and outputs) read each value

    def fail(self, node: Any, why: str) -> EcoAccError:
        return EcoAccError(
            f"{self.path}: node '{node.name or node.op_type}' ({node.op_type}): {why}"
        )

    def visit(self, node: Any) -> None:
        if node.op_type not in SUPPORTED_OPS:
            raise EcoAccError(
                f"{self.path}: unsupported ONNX operator {node.op_type} "
                f"(supported: {', '.join(SUPPORTED_OPS)})"
            )
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        getattr(self, f"_{node.op_type.lower()}")(node, attrs)

    def _buffer(self, onnx_name: str, size: int, kind: str = "float") -> str:
        name = f"t{len(self.tensors)}"
        self.tensors[onnx_name] = Tensor(name, size, kind)
        return name

    def _input(self, node: Any, index: int) -> Tensor:
        name = node.input[index]
        if name not in self.tensors:
            raise self.fail(node, f"input '{name}' is not computed before this node")
        return self.tensors[name]

    def _constant(self, node: Any, index: int) -> np.ndarray:
        name = node.input[index]
        if name not in self.init:
            raise self.fail(node, f"input '{name}' must be a constant initializer")
        return self.init[name]

    def _add_constant(self, values: np.ndarray) -> str:
        name = f"K{len(self.constants)}"
        self.constants[name] = np.ascontiguousarray(values, dtype=np.float32)
        return name

    def _gemm(self, node: Any, attrs: dict[str, Any]) -> None:
        if (
            attrs.get("transA", 0)
            or attrs.get("alpha", 1.0) != 1.0
            or attrs.get("beta", 1.0) != 1.0
        ):
            raise self.fail(node, "only transA = 0, alpha = 1, beta = 1 are supported")
        x = self._input(node, 0)
        w = self._constant(node, 1)
        w = w.T if attrs.get("transB", 0) else w  # (K, N)
        if w.ndim != 2 or w.shape[0] != x.size:
            raise self.fail(node, f"weight shape {w.shape} does not fit an input of {x.size}")
        n = int(w.shape[1])
        bias = self._constant(node, 2).reshape(-1) if len(node.input) > 2 else np.zeros(n)
        if bias.size not in (1, n):
            raise self.fail(node, f"bias of {bias.size} values does not fit {n} outputs")
        bias = np.broadcast_to(bias, (n,))
        params = {
            "w": self._add_constant(w),
            "b": self._add_constant(bias),
            "k": x.size,
            "stride": padded_columns(n),
        }
        self.macs += x.size * n
        out = self._buffer(node.output[0], n)
        self.ops.append(Op("gemm", out, [x.name], n, params))

    def _elementwise_out(self, node: Any, x: Tensor) -> str:
        """The output buffer of an elementwise op: its input's own when nothing else reads
        it (in place: the same values, half the stack of a 256-wide layer)."""
        if x.name != "in" and self.uses[node.input[0]] == 1:
            self.tensors[node.output[0]] = x
            return x.name
        return self._buffer(node.output[0], x.size)

    def _unary(self, node: Any, kind: str, params: dict[str, Any] | None = None) -> None:
        x = self._input(node, 0)
        out = self._elementwise_out(node, x)
        self.ops.append(Op(kind, out, [x.name], x.size, params or {}))

    def _relu(self, node: Any, attrs: dict[str, Any]) -> None:
        self._unary(node, "relu")

    def _tanh(self, node: Any, attrs: dict[str, Any]) -> None:
        self._unary(node, "tanh")

    def _sigmoid(self, node: Any, attrs: dict[str, Any]) -> None:
        self._unary(node, "sigmoid")

    def _clip(self, node: Any, attrs: dict[str, Any]) -> None:
        bounds = []
        for index, default in ((1, -np.inf), (2, np.inf)):
            has = len(node.input) > index and node.input[index]
            bounds.append(float(self._constant(node, index).reshape(())) if has else default)
        if not all(np.isfinite(bounds)):
            raise self.fail(node, "Clip needs finite constant min and max")
        self._unary(node, "clip", {"low": bounds[0], "high": bounds[1]})

    def _binary(self, node: Any, kind: str) -> None:
        a = self._input(node, 0)
        if node.input[1] in self.tensors:
            b = self._input(node, 1)
            if b.size != a.size:
                raise self.fail(node, f"operands of {a.size} and {b.size} values")
            out = self._buffer(node.output[0], a.size)
            self.ops.append(Op(kind, out, [a.name, b.name], a.size))
            return
        const = self._constant(node, 1).reshape(-1)
        if const.size not in (1, a.size):
            raise self.fail(node, f"constant of {const.size} values does not broadcast to {a.size}")
        name = self._add_constant(np.broadcast_to(const, (a.size,)))
        out = self._elementwise_out(node, a)
        self.ops.append(Op(kind + "_const", out, [a.name], a.size, {"c": name}))

    def _mul(self, node: Any, attrs: dict[str, Any]) -> None:
        self._binary(node, "mul")

    def _add(self, node: Any, attrs: dict[str, Any]) -> None:
        self._binary(node, "add")

    def _argmax(self, node: Any, attrs: dict[str, Any]) -> None:
        if attrs.get("axis", 0) != 1 or attrs.get("select_last_index", 0):
            raise self.fail(node, "only ArgMax over axis 1, first index, is supported")
        x = self._input(node, 0)
        out = self._buffer(node.output[0], 1, kind="index")
        self.ops.append(Op("argmax", out, [x.name], 1, {"n": x.size}))

    def _gather(self, node: Any, attrs: dict[str, Any]) -> None:
        table = self._constant(node, 0).reshape(-1)
        if attrs.get("axis", 0) != 0 or node.input[1] not in self.tensors:
            raise self.fail(node, "only Gather of a constant vector by a computed index")
        index = self._input(node, 1)
        if index.kind != "index":
            raise self.fail(node, "the Gather index must come from ArgMax")
        name = self._add_constant(table)
        out = self._buffer(node.output[0], 1)
        self.ops.append(Op("gather", out, [index.name], 1, {"table": name, "n": table.size}))


#: Output columns per register block of the runtime's Gemm: 4 vectors of 8 floats keep the
#: sums in registers (docs/studies/networks_in_c.md).
VECTOR_LANES = 8
VECTORS_PER_BLOCK = 4


def padded_columns(n: int) -> int:
    """A Gemm's output columns as stored: whole vectors (zero weights pad the last one)."""
    return -(-n // VECTOR_LANES) * VECTOR_LANES


def reference_forward(net: CNetwork, x: np.ndarray) -> np.ndarray:
    """The generated C's arithmetic in numpy float32 (sequential sums), for golden data."""
    values: dict[str, np.ndarray] = {net.input_name: np.asarray(x, dtype=np.float32).ravel()}
    for op in net.ops:
        values[op.out] = _apply(op, values, net.constants)
    return values[net.output_name].astype(np.float64)


def _apply(op: Op, values: dict[str, np.ndarray], constants: dict[str, np.ndarray]) -> np.ndarray:
    x = values[op.inputs[0]]
    p = op.params
    if op.kind == "gemm":
        acc = constants[p["b"]].copy()
        w = constants[p["w"]]
        for k in range(p["k"]):  # sequential order, float32 at every step
            acc = (acc + x[k] * w[k]).astype(np.float32)
        return acc
    if op.kind == "relu":
        return np.maximum(x, np.float32(0.0))
    if op.kind == "tanh":
        return tanh_c(x)
    if op.kind == "sigmoid":
        return sigmoid_c(x)
    if op.kind == "clip":
        return np.clip(x, np.float32(p["low"]), np.float32(p["high"])).astype(np.float32)
    if op.kind in ("mul", "add"):
        y = values[op.inputs[1]]
        return (x * y if op.kind == "mul" else x + y).astype(np.float32)
    if op.kind in ("mul_const", "add_const"):
        c = constants[p["c"]]
        return (x * c if op.kind == "mul_const" else x + c).astype(np.float32)
    if op.kind == "argmax":
        return np.array([int(np.argmax(x))])
    if op.kind == "gather":
        return constants[p["table"]][int(x[0])].reshape(1)
    raise AssertionError(op.kind)
