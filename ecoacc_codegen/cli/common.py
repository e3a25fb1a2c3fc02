"""Arguments and parsing shared by several subcommands."""

from __future__ import annotations

import argparse
import logging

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


def setup_logging(prog: str, level: int = logging.INFO) -> None:
    """Library log records to stderr as ``prog: level: message`` (the CLI's only set-up)."""
    handler = logging.StreamHandler()
    handler.setFormatter(_LowerCaseLevel(f"{prog}: %(levelname)s: %(message)s"))
    root = logging.getLogger("ecoacc_codegen")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


class _LowerCaseLevel(logging.Formatter):
    """``warning:`` rather than ``WARNING:``, as argparse and the error lines write."""

    def format(self, record: logging.LogRecord) -> str:
        record.levelname = record.levelname.lower()
        return super().format(record)
