"""The results report: ``report.md`` with traceable numbers, its figures and sources."""

from .document import STATE_FILE, write_report

__all__ = ["STATE_FILE", "write_report"]
