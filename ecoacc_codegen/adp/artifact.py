"""Train, export, validate and find the ADP value-network artefact.

``value_net-<table hash>.onnx`` with ``.json`` (training report, ONNX
validation, metadata) and ``_loss.png`` beside it. A model is matched to its
DP table by the table's content hash (in the ONNX metadata): the shipped model
(package data) is used when it matches, else one in the artefacts folder,
else it is trained.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..dp.table import ValueTable
from ..fileio import write_json_atomic
from .network import TrainingReport, train_value_network
from .onnx_model import OnnxValueFunction, export_onnx, validate_with_onnxruntime

VALIDATION_POINTS = 5000


#: ADP settings that change the fitted network (the look-ahead ones do not).
TRAINING_KEYS = (
    "hidden_layers",
    "hidden_units",
    "activation",
    "epochs",
    "batch_size",
    "learning_rate",
    "holdout_fraction",
    "slope_loss_weight",
    "feasible_value_cap",
    "seed",
)


def model_stem(table: ValueTable, config: Config) -> str:
    """File stem: the table's content hash and a hash of the training settings."""
    settings = json.dumps({k: getattr(config.adp, k) for k in TRAINING_KEYS}, sort_keys=True)
    return (
        f"value_net-{table.content_hash[:12]}-{hashlib.sha256(settings.encode()).hexdigest()[:8]}"
    )


def shipped_model_dir() -> Path:
    return Path(str(resources.files("ecoacc_codegen") / "data" / "models"))


def train_adp_model(
    table: ValueTable, config: Config, folder: str | Path, progress: bool = True
) -> tuple[Path, dict[str, Any]]:
    """Fit, export (ONNX), validate with onnxruntime; returns the ONNX path and the report."""
    from ..plots import plot_loss_curve

    net, report = train_value_network(table, config.adp, progress=progress)
    folder = Path(folder)
    stem = model_stem(table, config)
    metadata = onnx_metadata(table, config, report)
    onnx_path = export_onnx(net, folder / f"{stem}.onnx", metadata)
    rng = np.random.default_rng(config.adp.seed)
    lows = np.array([a.min for a in table.axes])
    highs = np.array([a.max for a in table.axes])
    states = rng.uniform(lows, highs, size=(VALIDATION_POINTS, 3))
    validation = validate_with_onnxruntime(net, onnx_path, states)
    summary = {
        "training": dataclasses.asdict(report),
        "onnx_validation": validation,
        "metadata": metadata,
        "onnx": onnx_path.name,
    }
    write_json_atomic(folder / f"{stem}.json", summary)
    plot_loss_curve(report, folder / f"{stem}_loss.png")
    return onnx_path, summary


def onnx_metadata(table: ValueTable, config: Config, report: TrainingReport) -> dict[str, Any]:
    adp = config.adp
    return {
        "kind": "ecoacc.adp_value_network",
        "inputs": "state[3] = gap_m, host_speed_mps, front_speed_mps (physical units)",
        "outputs": "value_and_logit[2] = cost-to-go J, feasibility logit (> 0: feasible)",
        "input_ranges": {
            name: [a.min, a.max]
            for name, a in zip(("gap_m", "speed_mps", "front_speed_mps"), table.axes, strict=True)
        },
        "table_content_hash": table.content_hash,
        "table_inputs_hash": table.metadata["inputs_hash"],
        "discount": table.discount,
        "architecture": f"{adp.hidden_layers} x {adp.hidden_units} {adp.activation}",
        "holdout_rrmse": report.holdout_rrmse,
        "holdout_rmse_J": report.holdout_rmse_J,
        "seed": adp.seed,
    }


def find_adp_model(table: ValueTable, config: Config, folder: str | Path) -> Path | None:
    """A model trained on this table: shipped first, then in ``folder``."""
    for candidate in (shipped_model_dir(), Path(folder)):
        path = candidate / f"{model_stem(table, config)}.onnx"
        if path.is_file():
            return path
    return None


def ensure_adp_model(
    table: ValueTable, config: Config, folder: str | Path, progress: bool = True
) -> OnnxValueFunction:
    """The value network for ``table``: found, or trained now and saved in ``folder``."""
    path = find_adp_model(table, config, folder)
    if path is None:
        path, _ = train_adp_model(table, config, folder, progress=progress)
    return OnnxValueFunction(path)
