"""``ecoacc study vehicles`` (the controllers on a family of cars), ``ecoacc study
adp-values`` (ADP-Forward with the network and with the DP tables as cost-to-go) and
``ecoacc study prediction`` (the front-speed predictors, and where the saving goes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..config import load_config
from ..fileio import write_text_atomic
from ..studies.vehicles import DEFAULT_VEHICLES, run_study, vehicle_from_file, write_study
from .common import add_artifacts_argument, add_cycles_argument, split_names
from .dp_cmd import add_training_arguments, config_with_training


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "study",
        help="studies across configurations (vehicles, adp-values, prediction)",
        description="Studies that run the controllers across configurations.",
    )
    actions = parser.add_subparsers(dest="study", required=True, metavar="STUDY")
    vehicles = actions.add_parser(
        "vehicles",
        parents=[common],
        help="DP-I / DP-II / IDM / oracle on a family of cars",
        description="For each vehicle (the --config with its own keys on top): find or solve "
        "its DP table, drive front, idm, dp1, dp2 and the oracle on the cycles under both "
        "protocols, and check the rule: DP-I and DP-II above the front vehicle and IDM with "
        "an oracle share of at least 0.45, no collision, no step beyond the gap limit (trip "
        "protocol). Writes vehicles.md, vehicles.json, vehicles.png and one JSON per vehicle "
        "(reused while its inputs are unchanged). Default vehicles: MC_AC75 cars of 1200, "
        "1400, 1600, 1850, 2100 and 2400 kg and the MC_AC59 car (1300 kg, gear ratio 6.8).",
    )
    vehicles.add_argument(
        "--vehicles",
        metavar="FILES",
        help="comma-separated vehicle files (TOML, any config keys; builtin:NAME too) "
        "instead of the default family",
    )
    add_cycles_argument(vehicles)
    vehicles.add_argument(
        "--out",
        default="results/vehicles",
        metavar="DIR",
        help="output folder (default: %(default)s)",
    )
    add_artifacts_argument(vehicles)
    vehicles.set_defaults(handler=_vehicles)
    adp_values = actions.add_parser(
        "adp-values",
        parents=[common],
        help="ADP-Forward with the network, its DP table and the controllers' table",
        description="Drive ADP-Forward's look-ahead with three cost-to-go functions: the "
        "value network, the DP table it was fitted to, and the DP controllers' table "
        "(trilinear interpolation), with DP-II beside: what the network's fit costs and "
        "what its table costs. Prints a Markdown table; --out writes it.",
    )
    add_cycles_argument(adp_values)
    adp_values.add_argument(
        "--protocol", choices=("trip", "paper"), default="trip", help="(default: %(default)s)"
    )
    adp_values.add_argument("--out", metavar="FILE.md", help="also write the table here")
    add_artifacts_argument(adp_values)
    adp_values.set_defaults(handler=_adp_values)
    _add_prediction_parser(actions, common)


def _add_prediction_parser(actions: argparse._SubParsersAction, common) -> None:
    prediction = actions.add_parser(
        "prediction",
        parents=[common],
        help="front-speed predictors: their error, and DP-II with each in closed loop",
        description="The error of each [dp] front_predictor (linear, hold, damped, "
        "regression) and of the DP chain's conditional mean, 1 and 2 steps ahead (RMSE and "
        "bias, m/s), on each training cycle: fitted on all training cycles and without the "
        "cycle. --closed-loop adds front, DP-I, DP-II with the named predictors and the "
        "oracle on the cycles: the oracle share, the mean gap, the time at either edge of "
        "the gap window and the energy per km (traction, regeneration, friction brake). "
        "Prints Markdown tables, writes prediction.json and prediction.md.",
    )
    prediction.add_argument(
        "--cycle",
        metavar="NAMES",
        help="comma-separated cycles (default: dp.train_cycles)",
    )
    prediction.add_argument(
        "--closed-loop",
        metavar="PREDICTORS",
        help="also drive DP-II with each of these comma-separated predictors (e.g. "
        "linear,damped,regression; preview: the front car's true next two speeds, a bound "
        "that no car can drive), beside front, DP-I and the oracle",
    )
    prediction.add_argument(
        "--protocol", choices=("trip", "paper"), default="trip", help="(default: %(default)s)"
    )
    prediction.add_argument(
        "--no-oracle", action="store_true", help="closed loop without the oracle (no share)"
    )
    prediction.add_argument(
        "--out",
        default="results/prediction",
        metavar="DIR",
        help="output folder (default: %(default)s)",
    )
    add_artifacts_argument(prediction)
    add_training_arguments(prediction)
    prediction.set_defaults(handler=_prediction)


def _vehicles(args: argparse.Namespace) -> int:
    base = load_config(args.config)
    family = (
        [vehicle_from_file(f) for f in split_names(args.vehicles)]
        if args.vehicles
        else list(DEFAULT_VEHICLES)
    )
    out = Path(args.out)

    def report(result) -> None:
        print(f"{result.vehicle}: done", flush=True)

    results = run_study(
        family, base, split_names(args.cycle), out, Path(args.artifacts), on_vehicle=report
    )
    paths = write_study(results, out)
    print(paths["markdown"].read_text(encoding="utf-8"))
    print(f"wrote {paths['markdown']}, {paths['json']} and {paths['figure']}")
    return 0


def _adp_values(args: argparse.Namespace) -> int:
    from ..studies.adp_values import (  # deferred: torch and onnxruntime
        markdown_table,
        run_adp_value_study,
    )

    config = load_config(args.config)
    rows = run_adp_value_study(config, split_names(args.cycle), args.protocol, Path(args.artifacts))
    text = markdown_table(rows, args.protocol, args.config)
    print(text)
    if args.out:
        write_text_atomic(Path(args.out), text + "\n")
        print(f"wrote {args.out}")
    return 0


def _prediction(args: argparse.Namespace) -> int:
    # deferred: numba (dp), loaded only for the command
    from ..studies.prediction import run_prediction_study, write_prediction_study

    config = config_with_training(args)
    study = run_prediction_study(
        config,
        split_names(args.cycle) if args.cycle else None,
        split_names(args.closed_loop) if args.closed_loop else (),
        args.protocol,
        Path(args.artifacts),
        with_oracle=not args.no_oracle,
    )
    paths = write_prediction_study(study, Path(args.out))
    print(paths["markdown"].read_text(encoding="utf-8"))
    print(f"wrote {paths['json']} and {paths['markdown']}")
    return 0
