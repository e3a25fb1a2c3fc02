"""The value network as an ONNX artefact, and a plain-numpy evaluator of it.

Export folds the normalisation into the first and last layers' weights, so the
graph is only Gemm and activation nodes: physical state in (gap m, host speed
m/s, front speed m/s), (value J, feasibility logit) out. The file is checked
with ``onnx.checker``, validated against the torch model with onnxruntime, and
carries ``metadata_props`` (grid ranges, units, table hash, toolkit version,
fit errors). :class:`OnnxValueFunction` runs it with numpy (what the
controller uses; the same arithmetic the exported C does).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper
from torch import nn

from ..activations import relu_c, sigmoid_c, tanh_c
from ..errors import EcoAccError
from ..onnx_io import export_checked_onnx
from .network import PhysicalValueNet

INPUT_NAME = "state"
OUTPUT_NAME = "value_and_logit"
#: float32 activations as the exported C computes them
ACTIVATIONS = {"Sigmoid": sigmoid_c, "Tanh": tanh_c, "Relu": relu_c}


def folded_sequential(net: PhysicalValueNet) -> nn.Sequential:
    """The MLP with input and output normalisation folded into its first and last Linear."""
    mlp = copy.deepcopy(net.mlp).double()
    first, last = mlp[0], mlp[-1]
    scale = net.input_scale.double()
    offset = net.input_offset.double()
    with torch.no_grad():
        first.bias -= first.weight @ (scale * offset)
        first.weight *= scale
        out_scale, out_offset = net.output_scale.double(), net.output_offset.double()
        last.weight *= out_scale[:, None]
        last.bias.copy_(last.bias * out_scale + out_offset)
    return mlp.float()


def export_onnx(net: PhysicalValueNet, path: str | Path, metadata: dict[str, Any]) -> Path:
    """Write the folded network as ONNX (checked) with ``metadata`` as metadata_props."""
    model = folded_sequential(net).eval()
    return export_checked_onnx(model, 3, INPUT_NAME, OUTPUT_NAME, path, metadata)


def validate_with_onnxruntime(
    net: PhysicalValueNet, path: str | Path, states: np.ndarray
) -> dict[str, float]:
    """Max absolute error of onnxruntime against the torch model, and relative to the largest
    value (normwise: pointwise ratios are meaningless where the value crosses zero)."""
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {INPUT_NAME: states.astype(np.float32)})[0]
    with torch.no_grad():
        want = net(torch.tensor(states, dtype=torch.float32)).numpy()
    abs_err = np.abs(got - want)
    return {
        "max_abs_error_value_J": float(abs_err[:, 0].max()),
        "max_rel_error_value": float(abs_err[:, 0].max() / np.abs(want[:, 0]).max()),
        "max_abs_error_logit": float(abs_err[:, 1].max()),
        "points": int(states.shape[0]),
    }


class OnnxValueFunction:
    """The exported value network evaluated with numpy (Gemm and activations, float32)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            model = onnx.load(str(self.path))
            onnx.checker.check_model(model)
        except (OSError, onnx.checker.ValidationError, Exception) as exc:
            raise EcoAccError(f"{self.path}: not a valid ONNX model: {exc}") from None
        self.metadata = {p.key: p.value for p in model.metadata_props}
        weights = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
        self.layers: list[tuple[str, Any]] = []
        for node in model.graph.node:
            if node.op_type == "Gemm":
                attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
                w = weights[node.input[1]]
                w = w.T if attrs.get("transB", 0) else w
                self.layers.append(
                    ("Gemm", (w.astype(np.float32), weights[node.input[2]].astype(np.float32)))
                )
            elif node.op_type in ACTIVATIONS:
                self.layers.append((node.op_type, None))
            else:
                raise EcoAccError(f"{self.path}: unsupported operator {node.op_type}")

    def __call__(
        self, gap_m: np.ndarray, speed_mps: np.ndarray, front_mps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(value J, feasibility logit) at the given states (any broadcastable shape)."""
        gap_m, speed_mps, front_mps = np.broadcast_arrays(gap_m, speed_mps, front_mps)
        x = np.stack([gap_m, speed_mps, front_mps], axis=-1).reshape(-1, 3).astype(np.float32)
        for op, params in self.layers:
            x = _sequential_gemm(x, *params) if op == "Gemm" else ACTIVATIONS[op](x)
        out = x.reshape((*gap_m.shape, 2)).astype(np.float64)
        return out[..., 0], out[..., 1]


def _sequential_gemm(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x @ w + b`` in float32, each output summed from the bias in input order: the
    exported C's arithmetic (a BLAS matmul sums in another order, which can move the
    look-ahead's choice where the value is flat)."""
    acc = np.broadcast_to(b, (x.shape[0], b.size)).astype(np.float32)
    for k in range(w.shape[0]):
        acc = acc + x[:, k : k + 1] * w[k]
    return acc
