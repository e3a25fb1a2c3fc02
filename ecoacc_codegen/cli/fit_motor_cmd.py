"""``ecoacc fit-motor``: fit the controller model to the motor map, report and plot it."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from ..config import load_config
from ..fileio import write_text_atomic
from ..model import ControllerModelFit, build_models
from .common import add_out_argument

PAPER_POWER_RRMSE = 0.1917
PAPER_LIMIT_RRMSE = 0.3000


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "fit-motor",
        parents=[common],
        help="fit P_mot and the force limits to the motor map",
        description="Least-squares fit of the paper's controller model to the motor map: "
        "P_mot(v, F_m) = c1 v + c2 v^3 + c3 v^5 + c4 v F_m + c5 v F_m^2 + c6 v^3 F_m and "
        "F_m,max(v) = min(F_bar, c0 + c1/v). Writes motor_fit.json and motor_fit.png.",
    )
    add_out_argument(parser, "results")
    parser.add_argument("--json", action="store_true", help="print the fit as JSON only")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    models = build_models(load_config(args.config))
    fit = models.controller.fit
    out = Path(args.out)
    json_path = write_text_atomic(out / "motor_fit.json", fit.to_json())
    # deferred: matplotlib (plots), loaded only to draw: every command imports this module
    from ..plots import plot_motor_fit

    png_path = plot_motor_fit(models, out / "motor_fit.png")
    if args.json:
        print(json.dumps(asdict(fit), indent=2, sort_keys=True))
    else:
        print(describe_fit(fit))
        print(f"wrote {json_path} and {png_path}")
    return 0


def describe_fit(fit: ControllerModelFit) -> str:
    """The fit as a few readable lines, beside the paper's RRMSEs."""
    names = ("c1 [W s/m]", "c2 [W s^3/m^3]", "c3 [W s^5/m^5]", "c4 [-]", "c5 [1/N]", "c6 [s^2/m^2]")
    lines = ["P_mot(v, F_m) = c1 v + c2 v^3 + c3 v^5 + c4 v F_m + c5 v F_m^2 + c6 v^3 F_m"]
    lines += [
        f"  {name:<15} {value: .6e}" for name, value in zip(names, fit.power_coeffs, strict=True)
    ]
    lines.append(
        f"  RRMSE {fit.power_rrmse:.4f} (paper {PAPER_POWER_RRMSE}); smallest loss "
        f"{fit.min_loss_W:.3g} W; non-negative-loss constraint "
        f"{'active' if fit.loss_constrained else 'inactive'}"
    )
    lines.append("F_m,max(v) = min(F_bar, c0 + c1/v), F_m,min(v) = -F_m,max(v)")
    lines.append(
        f"  F_bar {fit.force_bar_N:.1f} N, c0 {fit.limit_c0_N:.2f} N, c1 {fit.limit_c1_W:.1f} W"
    )
    lines.append(f"  RRMSE {fit.limit_rrmse:.4f} (paper {PAPER_LIMIT_RRMSE})")
    if fit.motor_top_speed_mps is not None:
        lines.append(
            f"top speed: the motoring limit reaches 0 at {fit.motor_top_speed_mps:.2f} m/s, "
            "which bounds the vehicle (with [constraints] speed_max_mps)"
        )
    return "\n".join(lines)
