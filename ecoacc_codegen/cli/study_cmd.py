"""``ecoacc study vehicles`` (the controllers on a family of cars), ``ecoacc study
gap-window`` (the controllers against the largest gap), ``ecoacc study adp-values``
(ADP-Forward with the network and with the DP tables as cost-to-go), ``ecoacc study
string-stability`` (a speed dip along a column of hosts) and ``ecoacc study prediction``
(the front-speed predictors, and where the saving goes)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..config import load_config
from ..fileio import write_text_atomic
from ..studies import gap_window as windows
from ..studies import string_stability as strings
from ..studies.vehicles import DEFAULT_VEHICLES, run_study, vehicle_from_file, write_study
from .common import (
    add_artifacts_argument,
    add_cycles_argument,
    add_executor_arguments,
    executor_options,
    split_names,
)
from .dp_cmd import add_training_arguments, config_with_training


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "study",
        help="studies across configurations (vehicles, gap-window, adp-values, "
        "string-stability, prediction)",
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
    _add_gap_window(actions, common)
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
    _add_string_stability(actions, common)
    _add_prediction_parser(actions, common)


def _add_string_stability(actions: argparse._SubParsersAction, common) -> None:
    dip = strings.Dip()
    parser = actions.add_parser(
        "string-stability",
        parents=[common],
        help="a speed dip of the front vehicle along a column of hosts",
        description="A column of --cars hosts, every one the same controller, behind a front "
        "vehicle that cruises at --speed-mps for --settle-s, dips by --dip-kmh (raised "
        "cosine: --down-s down, --hold-s held, --up-s up) and cruises again for "
        "--recover-s. Host 1 follows the front vehicle, host i the host ahead of it. Every "
        "column is driven with the dip and without it; a car's deviation is the difference "
        "(for a settled column: from the cruise speed; a host still settling is measured by "
        "what the dip changed). For each car: the peak deviation from the dip's start on, "
        "and the car-to-car gain |dv_i|/|dv_(i-1)|; a column is string stable when every "
        "gain is at most 1. Prints the table; writes string_stability.json and .png to "
        "--out. The oracle is left out (it needs the car ahead's future). A learned policy "
        "without a model for the settings is left out with one line; DP tables are solved "
        "into --artifacts/dp when missing.",
    )
    parser.add_argument(
        "--policy",
        default=",".join(strings.STUDY_POLICIES),
        metavar="NAMES",
        help="comma-separated controllers (default: %(default)s)",
    )
    parser.add_argument(
        "--cars", type=int, default=strings.DEFAULT_CARS, help="hosts (default: %(default)s)"
    )
    parser.add_argument(
        "--speed-mps",
        type=float,
        default=dip.speed_mps,
        help="cruise speed in m/s (default: %(default)s)",
    )
    parser.add_argument(
        "--dip-kmh",
        type=float,
        default=round(3.6 * dip.dip_mps, 6),
        help="depth of the front vehicle's dip in km/h (default: %(default)s)",
    )
    for name, default, what in (
        ("settle-s", dip.settle_s, "cruise before the dip, for the hosts to settle"),
        ("down-s", dip.down_s, "the fall"),
        ("hold-s", dip.hold_s, "at the bottom"),
        ("up-s", dip.up_s, "the rise back"),
        ("recover-s", dip.recover_s, "cruise after the dip"),
    ):
        parser.add_argument(
            f"--{name}", type=float, default=default, help=f"seconds: {what} (default: %(default)s)"
        )
    parser.add_argument(
        "--initial-gap-m",
        type=float,
        default=strings.StudySetup().initial_gap_m,
        help="every host's gap to the car ahead at the start (default: %(default)s)",
    )
    parser.add_argument(
        "--c-export",
        metavar="DIR",
        help="also run the column with the exported C step functions of this export folder "
        "(e.g. generated; built with gcc, driven through ctypes) and compare; DP-I and DP-II "
        "also in Python on the table as that export codes it (what the C computes)",
    )
    parser.add_argument(
        "--out",
        default="results/string_stability",
        metavar="DIR",
        help="output folder (default: %(default)s)",
    )
    add_artifacts_argument(parser)
    parser.set_defaults(handler=_string_stability)


def _add_gap_window(actions: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    gaps = ",".join(f"{g:g}" for g in windows.DEFAULT_GAPS_M)
    parser = actions.add_parser(
        "gap-window",
        parents=[common],
        help="what a longer sensor range is worth: the controllers against the largest gap",
        description="For each largest gap (--gaps, [constraints] gap_max_m on top of "
        "--config): find or solve the DP table of that window and drive front, idm, dp1, dp2 "
        "and the oracle (the bound of the same window) on the cycles; report km/kWh in % of "
        "the front vehicle and the oracle share. The grids follow the window: DP gap step = "
        f"largest gap / {windows.DP_GAP_CELLS}, oracle gap step = largest gap / "
        f"{windows.ORACLE_GAP_CELLS}, "
        "each at least 1 m and at most the config's; the tables use [dp] solver = "
        "'accelerated', evaluation_sweeps = 20 unless --config-solver. ADP, DQN and DDPG "
        "join with --learned (each window trains its own models where missing). Writes "
        "gap_window.md, "
        "gap_window.json, gap_window.png and one JSON per window (reused while its inputs "
        "are unchanged); a window's table and cycles are executor tasks.",
    )
    parser.add_argument(
        "--gaps",
        default=gaps,
        metavar="METRES",
        help="comma-separated largest gaps [m], each at least the initial gap "
        "([simulation] initial_gap_m) (default: %(default)s)",
    )
    add_cycles_argument(parser)
    parser.add_argument(
        "--protocol", choices=("trip", "paper"), default="trip", help="(default: %(default)s)"
    )
    parser.add_argument(
        "--config-solver",
        action="store_true",
        help="solve the tables with the config's [dp] solver and evaluation_sweeps "
        "(default: accelerated, 20 sweeps)",
    )
    parser.add_argument(
        "--learned",
        default="",
        metavar="NAMES",
        help=f"also drive these learned controllers (comma-separated of "
        f"{', '.join(windows.LEARNED)}, or 'all'): each window's models are found in "
        "--artifacts or among the shipped ones, else trained first with --config's [adp] "
        "and [rl] settings (minutes per model and window; [adp] seeds = 1 in your config "
        "cuts ADP's) (default: none)",
    )
    parser.add_argument(
        "--out", default="results/gap_window", metavar="DIR", help="(default: %(default)s)"
    )
    add_artifacts_argument(parser)
    add_executor_arguments(parser)
    parser.set_defaults(handler=_gap_window)


def _gap_window(args: argparse.Namespace) -> int:
    base = load_config(args.config)
    gaps = windows.check_gaps(windows.parse_gaps(args.gaps), base)  # refused before any work
    learned = windows.LEARNED if args.learned == "all" else split_names(args.learned)
    options = windows.StudyOptions(
        tuple(split_names(args.cycle)),
        args.protocol,
        fast_dp=not args.config_solver,
        executor=executor_options(args),
        learned=windows.check_learned(learned),
    )
    out = Path(args.out)

    def report(result, reused: bool) -> None:
        print(
            windows.summary_line(result) + (" (reused)" if reused else ""),
            file=sys.stderr,
            flush=True,
        )

    results = windows.run_study(
        base, gaps, options, out, Path(args.artifacts), not args.quiet, on_window=report
    )
    paths = windows.write_study(results, options, base.source, out)
    print(paths["markdown"].read_text(encoding="utf-8"))
    print(f"wrote {paths['markdown']}, {paths['json']} and {paths['figure']}")
    return 0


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
        "that no car can drive; preview-SECONDS, e.g. preview-10: a DP over a V2V preview "
        "of the front car's speeds that long; predicted-SECONDS: the same DP over the "
        "[dp] front_predictor's speeds; accel-chain: DP-I and DP-II over a table whose "
        "front-car chain carries the front acceleration, solved per training set; "
        "accel-step: DP-I with that chain's one-step expectation over the first-order "
        "table, what C could carry at its size), beside "
        "front, DP-I and the oracle",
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


def _string_stability(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    dip = strings.Dip(
        speed_mps=args.speed_mps,
        dip_mps=args.dip_kmh / 3.6,
        settle_s=args.settle_s,
        down_s=args.down_s,
        hold_s=args.hold_s,
        up_s=args.up_s,
        recover_s=args.recover_s,
    )
    setup = strings.StudySetup(dip, args.cars, args.initial_gap_m)

    def report(result) -> None:
        runner = {"python": "", "c": " (exported C)"}.get(result.runner, " (exported table)")
        print(f"{result.policy}{runner}: overall gain {result.overall_gain:.3f}", flush=True)

    outcome = strings.run_study(
        split_names(args.policy),
        setup,
        config,
        Path(args.artifacts),
        Path(args.c_export) if args.c_export else None,
        on_result=report,
    )
    paths = strings.write_study(outcome, Path(args.out))
    print(strings.summary(outcome))
    print(f"wrote {paths['json']} and {paths['figure']}")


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
