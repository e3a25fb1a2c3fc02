"""Arguments and parsing shared by several subcommands."""

from __future__ import annotations

import argparse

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
