"""The report's figures, drawn from the result files (not from objects of the run)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..config import load_config
from ..model import build_models
from ..simulation.simulator import SimResult


def load_runs(npz_path: Path) -> list[SimResult]:
    """The closed-loop trajectories of ``trajectories.npz`` (``policy|cycle|protocol|key``)."""
    runs: dict[tuple[str, str, str], dict[str, np.ndarray]] = {}
    with np.load(npz_path) as data:
        for name in data.files:
            policy, cycle, protocol, key = name.split("|")
            runs.setdefault((policy, cycle, protocol), {})[key] = data[name]
    return [SimResult(p, c, pr, traj) for (p, c, pr), traj in runs.items()]


def cycle_figure(runs: list[SimResult], cycle: str, path: Path) -> Path:
    """Speed, distance and gap over time on one cycle, both protocols side by side."""
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_runs

    return plot_runs([r for r in runs if r.cycle == cycle], path)


def motor_fit_figure(config_toml: Path, path: Path) -> Path:
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_motor_fit

    return plot_motor_fit(build_models(load_config(config_toml)), path)


def value_table_figure(npz_path: Path, path: Path) -> Path:
    # deferred: numba (dp) and matplotlib (plots), loaded only to draw
    from ..dp.table import load_value_table
    from ..plots import plot_value_table

    return plot_value_table(load_value_table(npz_path), path)


def loss_figure(adp_metrics: dict[str, Any], path: Path) -> Path:
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_loss_curve

    return plot_loss_curve(SimpleNamespace(**adp_metrics["training"]), path)


def reward_figure(rl_metrics: dict[str, Any], title: str, path: Path) -> Path:
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_episode_rewards

    return plot_episode_rewards(SimpleNamespace(**rl_metrics["episodes"]), title, path)
