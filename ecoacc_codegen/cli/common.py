"""Arguments and parsing shared by several subcommands."""

from __future__ import annotations

import argparse
import logging
import sys

from ..cycles import EVALUATION_CYCLES
from ..executor import EXECUTORS, ExecutorOptions

DEFAULT_ARTIFACTS = "artifacts"


def split_names(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]`` (comma-separated command-line lists)."""
    return [name.strip() for name in text.split(",") if name.strip()]


def add_artifacts_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--artifacts",
        default=DEFAULT_ARTIFACTS,
        metavar="DIR",
        help="where DP tables and ADP models are found or cached (default: %(default)s)",
    )


def add_out_argument(parser: argparse.ArgumentParser, default: str) -> None:
    """``--out DIR``: the command's output folder."""
    parser.add_argument(
        "--out", default=default, metavar="DIR", help="output folder (default: %(default)s)"
    )


def add_cycles_argument(parser: argparse.ArgumentParser) -> None:
    """``--cycle NAMES``: comma-separated cycles, by default the evaluation cycles."""
    parser.add_argument(
        "--cycle",
        default=",".join(EVALUATION_CYCLES),
        metavar="NAMES",
        help="comma-separated cycles (default: %(default)s)",
    )


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor local|ray`` and ``--ray-address``: where the command's tasks run."""
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="local: the tasks one after another in this process; ray: as Ray tasks, on a "
        "local Ray started on this machine's cores or on --ray-address's cluster; the "
        "artefacts come back to this machine's folders either way (default: %(default)s)",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="join a running Ray cluster: 'auto' (the one this machine's 'ray start' "
        "joined) or HOST:PORT of its head (default: start a local Ray; see docs/ray.md)",
    )


def executor_options(args: argparse.Namespace) -> ExecutorOptions:
    return ExecutorOptions(args.executor, args.ray_address)


def setup_logging(prog: str, level: int = logging.INFO) -> None:
    """Library log records: progress (INFO, DEBUG) on stdout as plain lines, warnings and
    errors on stderr as ``prog: warning: message`` (the CLI's only logging set-up)."""
    progress = logging.StreamHandler(sys.stdout)
    progress.setFormatter(logging.Formatter("%(message)s"))
    progress.addFilter(lambda record: record.levelno < logging.WARNING)
    problems = logging.StreamHandler(sys.stderr)
    problems.setFormatter(_LowerCaseLevel(f"{prog}: %(levelname)s: %(message)s"))
    problems.setLevel(logging.WARNING)
    root = logging.getLogger("ecoacc_codegen")
    root.handlers[:] = [progress, problems]
    root.setLevel(level)
    root.propagate = False


def add_verbosity_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "-q", "--quiet", action="store_true", help="warnings and errors only (no progress)"
    )
    group.add_argument("-v", "--verbose", action="store_true", help="also debug messages")


def log_level(args: argparse.Namespace) -> int:
    if getattr(args, "quiet", False):
        return logging.WARNING
    return logging.DEBUG if getattr(args, "verbose", False) else logging.INFO


class _LowerCaseLevel(logging.Formatter):
    """``warning:`` rather than ``WARNING:``, as argparse and the error lines write."""

    def format(self, record: logging.LogRecord) -> str:
        record.levelname = record.levelname.lower()
        return super().format(record)
