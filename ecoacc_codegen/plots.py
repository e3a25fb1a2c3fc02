"""PNG figures: closed-loop runs (the paper's speed / distance / gap figures) and the motor fit."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt
import numpy as np

from .fileio import save_figure_atomic
from .model import Models
from .simulation.simulator import SimResult


def plot_runs(runs: Sequence[SimResult], path: str | Path) -> Path:
    """Speed, distance and gap over time; one column per (cycle, protocol)."""
    panels = list(dict.fromkeys((r.cycle, r.protocol) for r in runs))
    fig, axes = plt.subplots(
        3, len(panels), figsize=(6.5 * len(panels), 9), squeeze=False, sharex="col"
    )
    for col, (cycle, protocol) in enumerate(panels):
        column = axes[:, col]
        for run in (r for r in runs if (r.cycle, r.protocol) == (cycle, protocol)):
            _plot_run(column, run)
        column[0].set_title(f"{cycle} ({protocol} protocol)")
        column[-1].set_xlabel("time [s]")
    for ax, label in zip(axes[:, 0], ("speed [m/s]", "distance [km]", "gap [m]"), strict=True):
        ax.set_ylabel(label)
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def _plot_run(column: np.ndarray, run: SimResult) -> None:
    traj = run.trajectory
    t = traj["time_s"]
    if run.policy == "front":
        column[0].plot(t, traj["speed_mps"], "k--", lw=1.0, label="front")
        column[1].plot(t, traj["distance_m"] / 1000.0, "k--", lw=1.0, label="front")
        return
    column[0].plot(t, traj["speed_mps"], lw=1.2, label=run.policy)
    column[1].plot(t, traj["distance_m"] / 1000.0, lw=1.2, label=run.policy)
    column[2].plot(t, traj["gap_m"], lw=1.2, label=run.policy)


def plot_motor_fit(models: Models, path: str | Path) -> Path:
    """Plant map vs fitted P_mot over speed x force, the fit's error, and the force limits."""
    plant, ctrl = models.plant, models.controller
    v = np.linspace(0.5, models.controller.fit.speed_max_mps, 160)
    share = np.linspace(-1.0, 1.0, 121)
    vv, ss = np.meshgrid(v, share, indexing="ij")
    fm = np.where(ss >= 0, ss * plant.force_max_N(vv), -ss * plant.force_min_N(vv))
    p_map = plant.electric_power_W(vv, fm) / 1e3
    p_fit = ctrl.motor_power_W(vv, fm) / 1e3
    fig, (ax_map, ax_err, ax_lim) = plt.subplots(1, 3, figsize=(17, 5))
    levels = np.linspace(p_map.min(), p_map.max(), 21)
    cs = ax_map.contourf(vv, fm / 1e3, p_map, levels=levels, cmap="coolwarm")
    ax_map.contour(vv, fm / 1e3, p_fit, levels=levels[::2], colors="k", linewidths=0.7)
    fig.colorbar(cs, ax=ax_map, label="battery power [kW]")
    ax_map.set_title(f"map (colour) vs fit (lines), RRMSE {ctrl.fit.power_rrmse:.4f}")
    err = ax_err.contourf(vv, fm / 1e3, p_fit - p_map, levels=21, cmap="PiYG")
    fig.colorbar(err, ax=ax_err, label="fit - map [kW]")
    ax_err.set_title("P_mot fit error")
    v_lim = np.linspace(0.1, models.controller.fit.speed_max_mps, 400)
    ax_lim.plot(v_lim, plant.force_max_N(v_lim) / 1e3, "k", label="map limit")
    ax_lim.plot(v_lim, plant.force_min_N(v_lim) / 1e3, "k")
    ax_lim.plot(v_lim, ctrl.force_max_N(v_lim) / 1e3, "r--", label="fit F_m,max / F_m,min")
    ax_lim.plot(v_lim, ctrl.force_min_N(v_lim) / 1e3, "r--")
    ax_lim.set_title(f"force limits, RRMSE {ctrl.fit.limit_rrmse:.4f}")
    ax_lim.legend()
    for ax in (ax_map, ax_err, ax_lim):
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel("motor wheel force [kN]")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def plot_value_table(
    table: Any, path: str | Path, front_speeds_mps: Sequence[float] = (0, 10, 20, 30)
) -> Path:
    """Slices of V(d, v) and of the optimal acceleration at a few front speeds."""
    fig, axes = plt.subplots(
        2, len(front_speeds_mps), figsize=(4.5 * len(front_speeds_mps), 8), squeeze=False
    )
    gap, speed = table.gap.points, table.speed.points
    accel = table.policy_accel_mps2
    for col, vf in enumerate(front_speeds_mps):
        f = int(np.argmin(np.abs(table.front_speed.points - vf)))
        value = np.where(table.feasible[:, :, f], table.value_J[:, :, f] / 3.6e6, np.nan)
        top = float(np.nanpercentile(value, 95)) if np.isfinite(value).any() else 1.0
        cs = axes[0, col].pcolormesh(
            gap, speed, value.T, shading="nearest", cmap="viridis", vmax=top
        )  # the barrier next to infeasible states saturates
        fig.colorbar(cs, ax=axes[0, col], label="V [kWh]")
        act = np.where(table.feasible[:, :, f], accel[:, :, f], np.nan)
        lim = float(np.nanmax(np.abs(act))) if np.isfinite(act).any() else 1.0
        cp = axes[1, col].pcolormesh(
            gap, speed, act.T, shading="nearest", cmap="RdBu_r", vmin=-lim, vmax=lim
        )
        fig.colorbar(cp, ax=axes[1, col], label="optimal dv/dt [m/s²]")
        axes[0, col].set_title(f"value, front speed {table.front_speed.points[f]:.0f} m/s")
        axes[1, col].set_title("optimal input (grey: infeasible)")
        for ax in axes[:, col]:
            ax.set_xlabel("gap [m]")
            ax.set_ylabel("host speed [m/s]")
            ax.set_facecolor("0.85")
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def plot_loss_curve(report: Any, path: str | Path) -> Path:
    """Training and held-out loss per epoch (log scale)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    epochs = np.arange(1, len(report.train_loss) + 1)
    ax.semilogy(epochs, report.train_loss, label="training")
    ax.semilogy(epochs, report.holdout_loss, label="held out")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (value MSE + slope term + 0.1 feasibility BCE)")
    ax.set_title(f"ADP value network: held-out RRMSE {report.holdout_rrmse:.4f}")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def plot_episode_rewards(log: Any, title: str, path: str | Path, window: int = 20) -> Path:
    """Episodic rewards during training (the paper's Fig. "Episodic rewards"), by cycle."""
    fig, ax = plt.subplots(figsize=(7, 4))
    returns = np.asarray(log.returns, dtype=float)
    cycles = np.asarray(log.cycles)
    for name in sorted(set(log.cycles)):
        idx = np.flatnonzero(cycles == name)
        ax.plot(idx + 1, returns[idx], ".", ms=3, alpha=0.5, label=f"{name}")
    if returns.size >= window:
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(
            np.arange(window, returns.size + 1), smooth, "k-", lw=1.2, label=f"mean of {window}"
        )
    ax.set_xlabel("episode")
    ax.set_ylabel("episodic reward (scaled)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
