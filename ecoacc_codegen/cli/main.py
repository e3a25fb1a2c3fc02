"""``ecoacc``: the toolkit's command line (one command, one subcommand per task)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .. import __version__
from ..errors import EcoAccError
from . import (
    adp_cmd,
    config_cmd,
    cycles_cmd,
    dp_cmd,
    evaluate_cmd,
    fit_motor_cmd,
    hil_cmd,
    pipeline_cmd,
    report_cmd,
    rl_cmd,
    scenario_cmd,
    study_cmd,
)
from .common import add_verbosity_arguments, log_level, setup_logging

SUBCOMMANDS = (
    config_cmd,
    cycles_cmd,
    fit_motor_cmd,
    dp_cmd,
    adp_cmd,
    rl_cmd,
    evaluate_cmd,
    hil_cmd,
    pipeline_cmd,
    report_cmd,
    study_cmd,
    scenario_cmd,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecoacc",
        description="Eco-ACC for a battery-electric car: models, drive cycles, DP value "
        "tables, the ADP value network, DQN/DDPG agents, closed-loop evaluation, HiL runs of "
        "the exported C over SocketCAN and the results report ('ecoacc-export' writes the C).",
        epilog="Every subcommand takes --config FILE (TOML); 'ecoacc config show' prints the "
        "effective configuration.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    add_verbosity_arguments(common)
    common.add_argument(
        "--config",
        metavar="FILE",
        help="TOML config (default: built-in defaults, the paper's values)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ecoacc`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging("ecoacc", log_level(args))
    try:
        return int(args.handler(args) or 0)
    except EcoAccError as exc:
        print(f"ecoacc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ecoacc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
