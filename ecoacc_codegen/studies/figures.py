"""The studies' figures: the vehicle study's (ratio and oracle share against the vehicle,
per cycle), the gap-window study's (ratio against the largest gap, per cycle) and the
string-stability study's (each car's speed, the gains)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..fileio import save_figure_atomic

if TYPE_CHECKING:
    from .gap_window import WindowResult
    from .string_stability import StudyOutcome
    from .vehicles import VehicleResult

_STYLE = {
    "idm": "C7",
    "dp1": "C0",
    "dp2": "C1",
    "adp": "C2",
    "dqn": "C3",
    "ddpg": "C4",
    "oracle": "k",
}


def vehicle_study_figure(
    results: Sequence[VehicleResult],
    controllers: Sequence[str],
    min_oracle_share: float,
    path: Path,
) -> Path:
    """Top: km/kWh in % of the front vehicle; bottom: each controller's oracle share against
    the study's rule ``min_oracle_share`` (trip protocol)."""
    # deferred: matplotlib, loaded only to draw
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the backend is chosen

    cycles = sorted({r["cycle"] for r in results[0].rows})
    labels = [f"{r.vehicle}\n{r.peak_accel_mps2:.2f} m/s²" for r in results]
    x = range(len(results))
    groups = _motor_groups(results)  # a line joins the cars of one motor only
    fig, axes = plt.subplots(2, len(cycles), figsize=(5.2 * len(cycles), 7.5), squeeze=False)
    for col, cycle in enumerate(cycles):
        top, bottom = axes[0, col], axes[1, col]
        for policy in ("idm", *controllers, "oracle"):
            for k, group in enumerate(groups):
                label = policy if k == 0 else None
                rows = [results[i].row(policy, cycle, "trip") for i in group]
                ratio = [row["ratio_vs_front_pct"] for row in rows]
                top.plot(group, ratio, "o-", color=_STYLE[policy], label=label)
                if policy in controllers:
                    share = [row["oracle_gain_share"] for row in rows]
                    bottom.plot(group, share, "o-", color=_STYLE[policy], label=label)
        top.axhline(100.0, color="0.5", lw=0.8)
        bottom.axhline(min_oracle_share, color="r", lw=0.8, ls="--", label="rule")
        top.set_title(f"{cycle} (trip protocol)")
        top.set_ylabel("km/kWh [% of front vehicle]")
        bottom.set_ylabel("oracle share")
        bottom.set_ylim(0.0, 1.0)
        for ax in (top, bottom):
            ax.set_xticks(list(x), labels, rotation=45, ha="right", fontsize=7)
            ax.grid(alpha=0.3)
        top.legend(fontsize=8)
        bottom.legend(fontsize=8)
    fig.suptitle("Vehicle study (trip protocol); under each car its peak motor force over its mass")
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def _motor_groups(results: Sequence[VehicleResult]) -> list[list[int]]:
    """Runs of consecutive vehicles with the same motor (indices)."""
    groups: list[list[int]] = []
    for i, result in enumerate(results):
        if groups and results[groups[-1][-1]].motor == result.motor:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def string_stability_figure(outcome: StudyOutcome, path: Path) -> Path:
    """One panel per controller (each car's speed from shortly before the dip; the exported
    C column dotted over it where run) and one of the car-to-car gains."""
    # deferred: matplotlib, loaded only to draw
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the backend is chosen

    dip = outcome.setup.dip
    python = [r for r in outcome.results if r.runner == "python"]
    in_c = {r.policy: r for r in outcome.results if r.runner == "c"}
    panels = len(python) + 1
    cols = min(panels, 3)
    rows = -(-panels // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.8 * rows), squeeze=False)
    flat = list(axes.ravel())
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, outcome.setup.cars + 1))
    for ax, result in zip(flat, python, strict=False):
        t = np.asarray(result.time_s)
        window = t >= dip.start_s - 30.0
        for i, speed in enumerate(result.speed_mps):
            label = "front" if i == 0 else f"car {i}"
            ax.plot(t[window], 3.6 * np.asarray(speed)[window], color=colours[i], label=label)
        if result.policy in in_c:
            for speed in in_c[result.policy].speed_mps[1:]:
                ax.plot(t[window], 3.6 * np.asarray(speed)[window], "k:", lw=0.9)
            ax.plot([], [], "k:", lw=0.9, label="exported C")
        verdict = "stable" if result.string_stable else "unstable"
        ax.set_title(f"{result.policy}: overall gain {result.overall_gain:.2f} ({verdict})")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("speed [km/h]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    gains_ax = flat[len(python)]
    for k, result in enumerate(python):
        cars = range(1, len(result.gains) + 1)
        gains_ax.plot(cars, result.gains, "o-", color=f"C{k}", label=result.policy)
        c = in_c.get(result.policy)
        if c is not None and not np.allclose(c.gains, result.gains, rtol=0.0, atol=1e-6):
            gains_ax.plot(cars, c.gains, "s--", color=f"C{k}", label=f"{result.policy} (C)")
        gains_ax.set_xticks(list(cars))
    gains_ax.axhline(1.0, color="r", lw=0.8, ls="--", label="gain 1")
    gains_ax.set_xlabel("car i")
    gains_ax.set_ylabel("|dv_i| / |dv_(i-1)|")
    gains_ax.set_title("car-to-car gain of the peak speed deviation")
    gains_ax.grid(alpha=0.3)
    gains_ax.legend(fontsize=8)
    for ax in flat[panels:]:
        ax.set_visible(False)
    fig.suptitle(
        f"String stability: {outcome.setup.cars} hosts, a {3.6 * dip.dip_mps:.0f} km/h dip "
        f"at {3.6 * dip.speed_mps:.0f} km/h"
    )
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)


def gap_window_figure(
    results: Sequence[WindowResult],
    policies: Sequence[str],
    protocol: str,
    radar_range_m: tuple[float, float],
    path: Path,
) -> Path:
    """Per cycle: km/kWh in % of the front vehicle against the largest gap (log axis), one
    line per policy (no point where the trip was not completed), the radar range shaded."""
    # deferred: matplotlib, loaded only to draw
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the backend is chosen

    cycles = list(dict.fromkeys(r["cycle"] for r in results[0].rows))
    gaps = [r.gap_max_m for r in results]
    fig, axes = plt.subplots(1, len(cycles), figsize=(5.0 * len(cycles), 4.2), squeeze=False)
    for ax, cycle in zip(axes[0], cycles, strict=True):
        ax.axvspan(*radar_range_m, color="0.9", label="radar range")
        for policy in policies:
            ratio = [r.row(policy, cycle)["ratio_vs_front_pct"] for r in results]
            ratio = [float("nan") if x is None else x for x in ratio]  # trip not completed
            ax.plot(gaps, ratio, "o-", color=_STYLE.get(policy), label=policy)
        ax.axhline(100.0, color="0.5", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(gaps, [f"{g:g}" for g in gaps], rotation=45, fontsize=8)
        ax.minorticks_off()
        ax.set_title(f"{cycle} ({protocol} protocol)")
        ax.set_xlabel("largest gap [m]")
        ax.set_ylabel("km/kWh [% of front vehicle]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("What a longer sensor range is worth: the ratio against the largest gap")
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
