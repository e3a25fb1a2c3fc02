"""``ecoacc-export``: the controllers as C sources (see ``ecoacc_codegen.export``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .. import __version__
from ..config import load_config
from ..errors import EcoAccError
from ..export.exporter import (
    AUTO_GRID,
    DEFAULT_TABLE_DTYPE,
    POLICIES,
    ExportRequest,
)
from ..export.folder import default_export_folder
from ..export.lut import DEFAULT_BARRIER_CELLS, STORAGE_TYPES
from ..export.prefix import check_prefix
from ..fileio import write_json_atomic
from ..verify.checks import export_checked
from ..verify.footprint import footprint_inputs, format_footprint, measure_footprint
from .common import (
    DEFAULT_ARTIFACTS,
    add_verbosity_arguments,
    log_level,
    setup_logging,
    split_names,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecoacc-export",
        description="Export the Eco-ACC controllers as C99 sources for an embedded target: "
        "the DP value table as a static const lookup table, the ONNX networks as plain C, "
        "one step function per policy, a Makefile, a test harness and manifest.json.",
        epilog="Then: make -C generated (gcc), make -C generated CC=clang, or "
        "make -C generated CC=powerpc-linux-gnu-gcc TARGET_FLAGS=-mcpu=750 LDFLAGS=-static. "
        "manifest.json records the configuration: an export into a folder that holds "
        "another configuration's export needs --force.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_verbosity_arguments(parser)
    parser.add_argument("--config", metavar="FILE", help="TOML config (default: built-in)")
    parser.add_argument(
        "--artifacts",
        default=DEFAULT_ARTIFACTS,
        metavar="DIR",
        help="where DP tables and trained models are found (default: %(default)s; "
        "shipped models are used first)",
    )
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="output folder (default: generated for the default configuration, "
        "generated-<config file stem> for --config FILE, e.g. generated-my_car)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace --out even if it holds the export of another configuration (or files "
        "that are no export); without it such a folder is refused",
    )
    parser.add_argument(
        "--policy",
        default="all",
        metavar="NAMES",
        help=f"comma-separated subset of {', '.join(POLICIES)}, or all (default: all; "
        "with all, policies without a trained model are skipped and listed)",
    )
    parser.add_argument(
        "--table-dtype",
        default=DEFAULT_TABLE_DTYPE,
        choices=sorted(STORAGE_TYPES),
        help="value table storage (default: %(default)s)",
    )
    parser.add_argument(
        "--table-grid",
        metavar="GAP_M,SPEED_MPS[,FRONT_MPS]",
        help="resample the value table to this coarser grid (split layout: the "
        "infeasibility barrier kept at the solved resolution, the steep cells next to it "
        "continued from the interior: {} below, {} above), e.g. 70,1,2; 'solved' for "
        "the grid as solved; default 'auto': the smallest candidate coding within the ROM "
        "budget that keeps DP-I and DP-II within 0.2 %% of the float64 tables in closed loop "
        "for this vehicle (measured at export, in the manifest)".format(*DEFAULT_BARRIER_CELLS),
    )
    parser.add_argument(
        "--no-closed-loop",
        action="store_true",
        help="skip measuring the table's closed-loop km/kWh change (DP-I, three cycles)",
    )
    parser.add_argument(
        "--report",
        action="store_true",
        help="then print the footprint of every step function and network: ROM, RAM, "
        "worst-case stack (gcc -fcallgraph-info) and instructions per call (callgrind, -O2, "
        "the golden input vectors); about a minute",
    )
    parser.add_argument(
        "--report-json", metavar="FILE", help="also write the footprint report as JSON"
    )
    parser.add_argument(
        "--prefix",
        default="ecoacc",
        metavar="NAME",
        help="prefix of every external symbol, macro, type and file of the export (a "
        "lower-case C identifier; default: %(default)s): two exports with different "
        "prefixes link into one program; also the CMake package and target NAME::NAME",
    )
    parser.add_argument(
        "--golden",
        metavar="DIR",
        help="then write the export's golden data (input vectors and the Python reference "
        "outputs) into DIR, as tests/golden/ holds them (scripts/export.sh)",
    )
    parser.add_argument(
        "--fmu",
        metavar="DIR",
        help="then build every exported policy as a co-simulation FMU into DIR: "
        "<prefix>_<policy>.fmu (FMI 3.0) and <prefix>_<policy>_fmi2.fmu (FMI 2.0), sources "
        "and an x86-64 Linux binary (see docs/fmu.md)",
    )
    return parser


def parse_grid(text: str | None) -> tuple[float, ...] | str | None:
    if text is None or text.strip() == AUTO_GRID:
        return AUTO_GRID
    if text.strip() == "solved":
        return None
    try:
        steps = tuple(float(p) for p in split_names(text))
    except ValueError:
        steps = ()
    if len(steps) not in (2, 3):
        raise EcoAccError(
            f"--table-grid must be GAP_M,SPEED_MPS[,FRONT_MPS] (numbers), got '{text}'"
        )
    if not all(s > 0 for s in steps):
        raise EcoAccError(f"--table-grid steps must be > 0, got '{text}'")
    return steps


def parse_policies(text: str) -> tuple[tuple[str, ...], bool]:
    names = split_names(text)
    if names == ["all"]:
        return POLICIES, False
    for name in names:
        if name not in POLICIES:
            raise EcoAccError(f"unknown policy '{name}' (known: {', '.join(POLICIES)}, all)")
    if not names:
        raise EcoAccError("--policy names no policy")
    return tuple(names), True


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("ecoacc-export", log_level(args))
    try:
        return _run(args)
    except EcoAccError as exc:
        print(f"ecoacc-export: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ecoacc-export: interrupted", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    """The export, then what the flags ask for: golden data, FMUs, the footprint report."""
    config = load_config(args.config)
    policies, explicit = parse_policies(args.policy)
    request = ExportRequest(
        policies=policies,
        table_dtype=args.table_dtype,
        table_grid=parse_grid(args.table_grid),
        closed_loop=not args.no_closed_loop,
        explicit=explicit,
        prefix=check_prefix(args.prefix),
        force=args.force,
    )
    out = Path(args.out) if args.out else default_export_folder(config)
    result = export_checked(config, Path(args.artifacts), out, request)
    _print_summary(result.manifest, result.out_dir)
    if args.golden:
        from ..verify.golden import write_golden  # deferred: torch, onnxruntime

        for path in write_golden(result.out_dir, Path(args.golden), config, Path(args.artifacts)):
            print(f"wrote {path}")
    if args.fmu:
        from ..export.fmu import build_fmus  # deferred: fmpy, only for FMUs

        fmus = build_fmus(result.out_dir, Path(args.fmu))
        print(f"wrote {len(fmus)} FMUs to {args.fmu}/")
    if args.report or args.report_json:
        _report(result.out_dir, config, Path(args.artifacts), args)
    return 0


def _report(out_dir: Path, config, artifacts: Path, args) -> None:
    print("footprint (gcc -O2, x86-64; callgrind over the golden input vectors) ...", flush=True)
    rows, networks = footprint_inputs(out_dir, config, artifacts)
    footprints = measure_footprint(out_dir, rows, networks)
    print(format_footprint(footprints))
    print(
        "stack: deepest call path in the exported code (library calls such as exp not "
        "included); PPC750 time: the x86 count at 1 instruction per cycle, a lower bound (the "
        "PowerPC build needs 1.7-6.3x the instructions: benchmarks/ppc_step.py)"
    )
    if args.report_json:
        data = {fp.name: fp.as_dict() for fp in footprints}
        write_json_atomic(Path(args.report_json), data)
        print(f"footprint report: {args.report_json}")


def _print_summary(manifest: dict, out_dir: Path) -> None:
    files = manifest["files"]
    total = sum(f["bytes"] for f in files.values())
    print(f"wrote {len(files) + 1} files ({total} bytes of source) to {out_dir}/")
    for key, what in (("value_table", "value table"), ("dp1_expected_table", "DP-I table")):
        table = manifest.get(key)
        if table:
            print(
                f"  {what}: {table['storage']}, {table['rom_bytes']} bytes ROM, max |error| "
                f"{table['max_abs_error_J']:.3g} J, mean {table['mean_abs_error_J']:.3g} J, "
                f"{table['feasibility_flips']} feasibility flips"
            )
    for name, comp in sorted(manifest["components"].items()):
        if "macs" in comp:
            print(f"  {name}: {comp['macs']} MACs, {comp['weight_bytes']} bytes of weights")
    for name, why in sorted(manifest["skipped"].items()):
        print(f"  {name}: {why}")


if __name__ == "__main__":
    sys.exit(main())
