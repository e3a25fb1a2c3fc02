"""The vehicle study's figure: ratio and oracle share against the vehicle, per cycle."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ..fileio import save_figure_atomic

if TYPE_CHECKING:
    from .vehicles import VehicleResult

_STYLE = {"idm": "C7", "dp1": "C0", "dp2": "C1", "oracle": "k"}


def vehicle_study_figure(results: Sequence[VehicleResult], path: Path) -> Path:
    """Top: km/kWh in % of the front vehicle; bottom: oracle share (trip protocol)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .vehicles import CONTROLLERS, MIN_ORACLE_SHARE

    cycles = sorted({r["cycle"] for r in results[0].rows})
    labels = [f"{r.vehicle}\n{r.peak_accel_mps2:.2f} m/s²" for r in results]
    x = range(len(results))
    fig, axes = plt.subplots(2, len(cycles), figsize=(5.2 * len(cycles), 7.5), squeeze=False)
    for col, cycle in enumerate(cycles):
        top, bottom = axes[0, col], axes[1, col]
        for policy in ("idm", *CONTROLLERS, "oracle"):
            ratio = [r.row(policy, cycle, "trip")["ratio_vs_front_pct"] for r in results]
            top.plot(x, ratio, "o-", color=_STYLE[policy], label=policy)
            if policy in CONTROLLERS:
                share = [r.row(policy, cycle, "trip")["oracle_gain_share"] for r in results]
                bottom.plot(x, share, "o-", color=_STYLE[policy], label=policy)
        top.axhline(100.0, color="0.5", lw=0.8)
        bottom.axhline(MIN_ORACLE_SHARE, color="r", lw=0.8, ls="--", label="rule")
        top.set_title(f"{cycle} (trip protocol)")
        top.set_ylabel("km/kWh [% of front vehicle]")
        bottom.set_ylabel("oracle share")
        bottom.set_ylim(0.0, 1.0)
        for ax in (top, bottom):
            ax.set_xticks(list(x), labels, rotation=45, ha="right", fontsize=7)
            ax.grid(alpha=0.3)
        top.legend(fontsize=8)
        bottom.legend(fontsize=8)
    fig.suptitle("Vehicle study: the car's peak motor force over its mass under each name")
    fig.tight_layout()
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
