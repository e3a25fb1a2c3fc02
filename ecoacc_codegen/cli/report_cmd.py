"""``ecoacc report``: report.md (and its figures) from a results folder of ``ecoacc pipeline``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..report import write_report
from ..report.readme import MAIN_BLOCK, README_BLOCKS, update_readme, write_results_page


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "report",
        parents=[common],
        help="write report.md from the pipeline's result files",
        description="Write report.md into a results folder of 'ecoacc pipeline': the paper's "
        "Table 'Comparisons of energy efficiency' for every cycle under both protocols beside "
        "the paper's figures, oracle shares, the motor fit, speed/distance/gap figures, value "
        "table slices, the ADP and RL training curves, the C footprint and the HiL runs. "
        "Every table number is read from a result file; report_sources.json says which.",
    )
    parser.add_argument(
        "--out",
        default="results",
        metavar="DIR",
        help="the pipeline's results folder; report.md goes there (default: %(default)s)",
    )
    parser.add_argument(
        "--readme",
        metavar="FILE",
        help="also put the headline table and figure into FILE between the "
        "'<!-- results:start -->' and '<!-- results:end -->' markers (the figure goes to "
        "docs/ beside FILE)",
    )
    parser.add_argument(
        "--readme-block",
        default=MAIN_BLOCK,
        choices=README_BLOCKS,
        help="which results block of --readme to fill: results (the main job's, default) or "
        "road (a run of 'ecoacc pipeline --config builtin:road', between '<!-- road:start "
        "-->' and '<!-- road:end -->'; its sources go to docs/results_files/road/)",
    )
    parser.add_argument(
        "--page",
        metavar="FILE.md",
        help="also write the report as a documentation page FILE.md, its figures in "
        "FILE_files/ beside it (docs/results.md in this repository)",
    )
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    path = write_report(Path(args.out))
    print(f"wrote {path} (+ report_sources.json and the figures)")
    if args.readme:
        update_readme(Path(args.out), Path(args.readme), args.readme_block)
        print(f"updated the {args.readme_block} block of {args.readme}")
    if args.page:
        print(f"wrote {write_results_page(Path(args.out), Path(args.page))}")
    return 0
