"""``ecoacc pipeline``: the main job on the shipped defaults, end to end.

Today: fit the controller model, compute (or reuse, by inputs hash) the DP
value table, evaluate every policy (front, IDM, DP-I, DP-II, oracle) on the
three built-in cycles under both protocols, write the results and figures.
Later stages (ADP/RL artefacts, C export, HiL) join here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import __version__
from ..config import load_config
from ..cycles import list_cycles
from ..evaluation import evaluate
from ..fileio import write_json_atomic, write_text_atomic
from ..model import build_models
from ..plots import plot_motor_fit, plot_runs, plot_value_table
from ..simulation.simulator import EvalProtocol
from ..tables import EVALUATION_COLUMNS, headline_table, markdown_table, text_table
from .common import add_artifacts_argument, split_names
from .fit_motor_cmd import describe_fit

#: The policies of the stages that have landed (ADP joins once it meets its targets).
PIPELINE_POLICIES = ("front", "idm", "dp1", "dp2", "oracle")


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "pipeline",
        parents=[common],
        help="the main job: fit, evaluate, tabulate, plot",
        description="Run the whole pipeline on the config (default: shipped defaults): fit "
        "the motor model, solve or reuse the DP table, evaluate every policy, and write "
        "results.md, results.json, motor_fit.*, value_table.png and closed_loop_*.png to --out.",
    )
    parser.add_argument(
        "--out", default="results", metavar="DIR", help="output folder (default: %(default)s)"
    )
    parser.add_argument(
        "--cycle",
        default=",".join(list_cycles()),
        metavar="NAMES",
        help="comma-separated cycles (default: %(default)s)",
    )
    add_artifacts_argument(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from ..dp.table import ensure_value_table, training_cycles
    from .dp_cmd import describe_table

    config = load_config(args.config)
    out = Path(args.out)
    print("[1/3] fitting the controller model to the motor map")
    models = build_models(config)
    write_text_atomic(out / "motor_fit.json", models.controller.fit.to_json())
    plot_motor_fit(models, out / "motor_fit.png")
    print(describe_fit(models.controller.fit))
    print("[2/3] DP-Backward value table (reused when its inputs hash matches)")
    table = ensure_value_table(config, models, training_cycles(config), Path(args.artifacts) / "dp")
    print(describe_table(table.metadata))
    plot_value_table(table, out / "value_table.png")
    print("[3/3] closed-loop evaluation of every policy on every cycle, both protocols")
    cycles = split_names(args.cycle)
    protocols = [p.value for p in EvalProtocol]
    result = evaluate(
        list(PIPELINE_POLICIES),
        cycles,
        protocols,
        config,
        models=models,
        artifacts_dir=args.artifacts,
    )
    write_json_atomic(out / "results.json", result.rows)
    for protocol in protocols:
        plot_runs(
            [r for r in result.runs if r.protocol == protocol], out / f"closed_loop_{protocol}.png"
        )
    write_text_atomic(out / "results.md", _markdown_report(result.rows, config.source))
    print(text_table(result.rows, EVALUATION_COLUMNS))
    print(f"wrote {out}/results.md, results.json, motor_fit.*, value_table.png, closed_loop_*.png")
    return 0


def _markdown_report(rows: list[dict], config_source: str) -> str:
    parts = [
        "# ecoacc results",
        "",
        f"ecoacc-codegen {__version__}, config: {config_source}. Energy is the plant's (motor "
        "map); 'model' is the controller model's energy for the same commands.",
    ]
    parts += [
        "",
        "## Headline: km/kWh ratio to the front vehicle in % (oracle share)",
        "",
        headline_table(rows),
    ]
    for protocol in EvalProtocol:
        selected = [r for r in rows if r["protocol"] == protocol.value]
        parts += [
            "",
            f"## {protocol.value} protocol",
            "",
            markdown_table(selected, EVALUATION_COLUMNS),
        ]
    return "\n".join(parts) + "\n"
