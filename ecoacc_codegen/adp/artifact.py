"""Train, export, validate and find the ADP value-network artefact.

``value_net-<table key>-<settings>.onnx`` with ``.json`` (training report, ONNX
validation, metadata) and ``_loss.png`` beside it. The network's DP table is
the controllers' table, or one with a finer speed grid (``[adp]
table_speed_refinement``). A model is matched to its table by the table's inputs
hash (in the file name and the ONNX metadata), which is known without solving
the table: the shipped model (package data) is used when it matches, else one
in the artefacts folder, else the table is solved (or reused) and the network
trained.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..dp.table import (
    ValueTable,
    ensure_value_table,
    find_value_table,
    inputs_hash,
    training_chain,
    training_cycles,
)
from ..errors import EcoAccError
from ..fileio import write_json_atomic
from ..model import Models, build_models
from ..resources import shipped_adp_models_dir
from ..simulation.validation import ranking_cycles, validation_score
from .controller import AdpForwardPolicy
from .network import PhysicalValueNet, TrainingReport, train_value_network
from .onnx_model import OnnxValueFunction, export_onnx, validate_with_onnxruntime

VALIDATION_POINTS = 5000


#: ADP settings that change the fitted network (the look-ahead ones do not;
#: ``table_speed_refinement`` is in the table's key).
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
    "seeds",
)


#: ADP-Forward's settings: they decide which of several networks drives best.
LOOK_AHEAD_KEYS = (
    "horizon_steps",
    "search_points",
    "search_levels",
    "safety_host_decel_mps2",
    "safety_front_decel_mps2",
)


def check_adp_pricing(config: Config) -> None:
    """Refuse ``[dp] energy`` other than the controller model's: ADP's look-ahead and its
    compiled kernel price moves with the controller model."""
    if config.dp.energy != "controller":
        raise EcoAccError(
            f"adp: its look-ahead prices moves with the controller model; [dp] energy = "
            f"'{config.dp.energy}' is for the DP table, DP-I and DP-II (train ADP with "
            "'controller')"
        )


def adp_table_config(config: Config) -> Config:
    """The config of the network's DP table: ``[dp]`` with its speed step divided by
    ``[adp] table_speed_refinement``."""
    step = config.dp.speed_step_mps / config.adp.table_speed_refinement
    return config.replace(dp=dataclasses.replace(config.dp, speed_step_mps=step))


def adp_table_key(config: Config, models: Models, train_cycles: Sequence[str]) -> str:
    """Inputs hash of the network's DP table (known without solving it)."""
    table_config = adp_table_config(config)
    return inputs_hash(table_config, models, training_chain(table_config, train_cycles))


def adp_value_table(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    folder: str | Path,
    progress: bool = True,
) -> ValueTable:
    """The network's DP table: loaded from ``folder`` if there, else solved and saved,
    starting from the controllers' coarser table (itself found or solved first)."""
    fine = adp_table_config(config)
    if fine.dp == config.dp:
        return ensure_value_table(config, models, train_cycles, folder, progress)
    start = ensure_value_table(config, models, train_cycles, folder, progress)
    return ensure_value_table(fine, models, train_cycles, folder, progress, start=start)


def find_adp_value_table(
    config: Config, models: Models, train_cycles: Sequence[str], folder: str | Path
) -> ValueTable | None:
    """The network's DP table if ``folder`` holds it (nothing is solved)."""
    table_config = adp_table_config(config)
    chain = training_chain(table_config, train_cycles)
    return find_value_table(table_config, models, chain, folder)


def model_stem(table_key: str, config: Config) -> str:
    """File stem: the table's inputs hash and a hash of the training settings (with the
    validation cycles and the look-ahead settings where the seed is chosen in closed loop)."""
    keys: dict[str, Any] = {k: getattr(config.adp, k) for k in TRAINING_KEYS}
    if config.adp.seeds > 1:
        keys["chosen_on"] = dataclasses.asdict(config.validation)
        keys["look_ahead"] = {k: getattr(config.adp, k) for k in LOOK_AHEAD_KEYS}
    settings = json.dumps(keys, sort_keys=True)
    return f"value_net-{table_key[:12]}-{hashlib.sha256(settings.encode()).hexdigest()[:8]}"


def train_adp_model(
    table: ValueTable, config: Config, folder: str | Path, progress: bool = True
) -> tuple[Path, dict[str, Any]]:
    """Fit, export (ONNX), validate with onnxruntime; returns the ONNX path and the report."""
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_loss_curve

    check_adp_pricing(config)
    folder = Path(folder)
    stem = model_stem(table.metadata["inputs_hash"], config)
    net, report, config, selection = _chosen_network(table, config, folder / stem, progress)
    metadata = onnx_metadata(table, config, report)
    onnx_path = export_onnx(net, folder / f"{stem}.onnx", metadata)
    rng = np.random.default_rng(config.adp.seed)
    lows = np.array([a.min for a in table.axes])
    highs = np.array([a.max for a in table.axes])
    states = rng.uniform(lows, highs, size=(VALIDATION_POINTS, 3))
    validation = validate_with_onnxruntime(net, onnx_path, states)
    summary = {
        "training": dataclasses.asdict(report),
        "selection": selection,
        "onnx_validation": validation,
        "metadata": metadata,
        "onnx": onnx_path.name,
    }
    write_json_atomic(folder / f"{stem}.json", summary)
    plot_loss_curve(report, folder / f"{stem}_loss.png")
    return onnx_path, summary


def _chosen_network(
    table: ValueTable, config: Config, scratch: Path, progress: bool
) -> tuple[PhysicalValueNet, TrainingReport, Config, dict[str, Any] | None]:
    """The network of ``[adp] seed`` or, with ``seeds > 1``, of the seed whose ADP-Forward
    scores best on the ranking cycles (:func:`validation_score`), with its config."""
    adp = config.adp
    if adp.seeds == 1:
        net, report = train_value_network(table, adp, progress=progress)
        return net, report, config, None
    models = build_models(config)
    best: tuple[float, PhysicalValueNet, TrainingReport, Config] | None = None
    candidates = []
    scratch.parent.mkdir(parents=True, exist_ok=True)
    for seed in range(adp.seed, adp.seed + adp.seeds):
        seeded = config.replace(adp=dataclasses.replace(adp, seed=seed))
        net, report = train_value_network(table, seeded.adp, progress=progress)
        figures = _validation_figures(net, seeded, models, table, scratch)
        candidates.append({"seed": seed, "holdout_rrmse": report.holdout_rrmse, **figures})
        if progress:
            print(f"ADP seed {seed}: ranking score {figures['score']:.4f}")
        if best is None or figures["score"] > best[0]:
            best = (figures["score"], net, report, seeded)
    assert best is not None
    _, net, report, chosen = best
    ranked_on = ", ".join(ranking_cycles(config, table.chain.cycles))
    rule = f"best validation score on {ranked_on} (trip protocol)"
    selection = {"rule": rule, "chosen_seed": chosen.adp.seed, "candidates": candidates}
    return net, report, chosen, selection


def _validation_figures(
    net: PhysicalValueNet, config: Config, models: Models, table: ValueTable, scratch: Path
) -> dict[str, Any]:
    """ADP-Forward with ``net`` (through its ONNX export, as it ships) on the ranking cycles
    of its table's training cycles."""
    path = export_onnx(net, scratch.with_name(f"{scratch.name}.seed{config.adp.seed}.onnx"), {})
    try:
        value_fn = OnnxValueFunction(path)
        make = functools.partial(AdpForwardPolicy, value_fn, models, config)
        return validation_score(make, models, config, table.chain.cycles)
    finally:
        path.unlink()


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


def shipped_adp_model(config: Config, models: Models) -> Path | None:
    """The shipped network for ``config`` (trained on its table's training cycles), or None."""
    key = adp_table_key(config, models, training_cycles(config))
    path = shipped_adp_models_dir() / f"{model_stem(key, config)}.onnx"
    return path if path.is_file() else None


def find_adp_model(table_key: str, config: Config, folder: str | Path) -> Path | None:
    """A model trained on the table of this key: shipped first, then in ``folder``."""
    for candidate in (shipped_adp_models_dir(), Path(folder)):
        path = candidate / f"{model_stem(table_key, config)}.onnx"
        if path.is_file():
            return path
    return None


def adp_model_path(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    artifacts_dir: str | Path,
    progress: bool = True,
) -> Path:
    """The value network for these training cycles: found in the shipped models or
    ``artifacts_dir/adp``, or trained now (its table solved into ``artifacts_dir/dp`` if
    missing)."""
    check_adp_pricing(config)
    artifacts_dir = Path(artifacts_dir)
    key = adp_table_key(config, models, train_cycles)
    path = find_adp_model(key, config, artifacts_dir / "adp")
    if path is None:
        table = adp_value_table(config, models, train_cycles, artifacts_dir / "dp", progress)
        path, _ = train_adp_model(table, config, artifacts_dir / "adp", progress=progress)
    return path


def ensure_adp_model(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    artifacts_dir: str | Path,
    progress: bool = True,
) -> OnnxValueFunction:
    """The value network of :func:`adp_model_path`, loaded."""
    return OnnxValueFunction(adp_model_path(config, models, train_cycles, artifacts_dir, progress))
