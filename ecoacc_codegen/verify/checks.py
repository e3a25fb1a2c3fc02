"""The export with its measurements: :func:`..export.exporter.export_policies` given the
closed-loop table coding and the footprint of this package."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..config import Config
from ..export.exporter import ExportChecks, ExportRequest, ExportResult, export_policies
from .closed_loop import table_closed_loop_change
from .coding import choose_coding
from .footprint import target_footprints

EXPORT_CHECKS = ExportChecks(
    choose_coding=choose_coding,
    closed_loop_change=table_closed_loop_change,
    footprints=target_footprints,
)


def export_checked(
    config: Config,
    artifacts_dir: Path,
    out_dir: Path,
    request: ExportRequest,
    progress: Callable[[str], None] | None = None,
) -> ExportResult:
    """``export_policies`` with :data:`EXPORT_CHECKS` (what ``ecoacc-export`` runs)."""
    return export_policies(config, artifacts_dir, out_dir, request, progress, checks=EXPORT_CHECKS)
