"""The results report: ``report.md`` with traceable numbers, its figures and sources."""

from .document import write_report

__all__ = ["write_report"]
