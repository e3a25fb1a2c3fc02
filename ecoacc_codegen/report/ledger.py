"""Traceable numbers: every number in a report table names the result file it came from.

A :class:`Ledger` reads JSON result files, formats values out of them into table cells, and
records for each cell the file (relative to the report folder), the JSON pointer (RFC 6901),
the format and the unit scale. ``report_sources.json`` holds that record; a test (and any
reviewer) re-reads every cited value and checks that it formats to the text in ``report.md``.
A table cell that is not cited must not contain a number.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import EcoAccError

#: A standalone number (not part of a name like ``dp1`` or ``wltc3b``).
NUMBER = re.compile(r"(?<![\w.])[-+]?\d[\d,]*(\.\d+)?(?![\w.])")


@dataclass(frozen=True)
class Ref:
    """One cited value: ``format(value * scale, fmt)`` of ``file`` at ``pointer``."""

    file: str  # relative to the report folder
    pointer: str
    fmt: str
    scale: float = 1.0

    def as_dict(self) -> dict[str, Any]:
        return {"file": self.file, "pointer": self.pointer, "fmt": self.fmt, "scale": self.scale}


@dataclass(frozen=True)
class Cell:
    """A table cell: ``template`` filled with the formatted cited values."""

    text: str
    template: str = "{}"
    refs: tuple[Ref, ...] = ()


@dataclass
class Ledger:
    """Reads result files for a report in ``folder`` and remembers where each number came from."""

    folder: Path
    tables: list[dict[str, Any]] = field(default_factory=list)
    _documents: dict[Path, Any] = field(default_factory=dict)

    def load(self, path: str | Path) -> Any:
        """The parsed JSON file (cached); relative paths are relative to the report folder."""
        full = self._resolve(path)
        if full not in self._documents:
            try:
                self._documents[full] = json.loads(full.read_text(encoding="utf-8"))
            except FileNotFoundError as exc:
                raise EcoAccError(f"{full}: result file missing (run 'ecoacc pipeline')") from exc
            except json.JSONDecodeError as exc:
                raise EcoAccError(f"{full}: not valid JSON ({exc})") from exc
        return self._documents[full]

    def get(self, path: str | Path, pointer: str) -> Any:
        return resolve_pointer(self.load(path), pointer)

    def num(self, path: str | Path, pointer: str, fmt: str, scale: float = 1.0) -> Cell:
        """A cell with one cited number; ``-`` (uncited, no number) where the value is null."""
        return self.cells("{}", [(path, pointer, fmt, scale)])

    def cells(self, template: str, parts: list[tuple]) -> Cell:
        """A cell of several cited numbers, e.g. ``"{} ({})"`` for a ratio and its share."""
        refs, values = [], []
        for part in parts:
            path, pointer, fmt, *rest = part
            scale = rest[0] if rest else 1.0
            value = self.get(path, pointer)
            if value is None:
                return Cell("-")
            refs.append(Ref(self.relative(path), pointer, fmt, scale))
            values.append(format_value(value, fmt, scale))
        return Cell(template.format(*values), template, tuple(refs))

    def table(self, headers: list[str], rows: list[list[str | Cell]]) -> str:
        """A Markdown table; the cells and their sources go into the ledger."""
        cells = [[c if isinstance(c, Cell) else Cell(str(c)) for c in row] for row in rows]
        for row in cells:
            for cell in row:
                if not cell.refs and NUMBER.search(cell.text):
                    raise EcoAccError(f"report: uncited number in table cell {cell.text!r}")
        self.tables.append(
            {
                "headers": headers,
                "rows": [
                    [
                        {
                            "text": c.text,
                            "template": c.template,
                            "refs": [r.as_dict() for r in c.refs],
                        }
                        for c in row
                    ]
                    for row in cells
                ],
            }
        )
        align = ["---:" if _numeric_column(cells, i) else ":---" for i in range(len(headers))]
        lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join(align) + " |"]
        lines += ["| " + " | ".join(c.text for c in row) + " |" for row in cells]
        return "\n".join(lines)

    def relative(self, path: str | Path) -> str:
        return os.path.relpath(self._resolve(path), self.folder)

    def sources(self) -> dict[str, Any]:
        """The ``report_sources.json`` object."""
        return {"tables": self.tables}

    def _resolve(self, path: str | Path) -> Path:
        path = Path(path)
        return (path if path.is_absolute() else self.folder / path).resolve()


def _numeric_column(cells: list[list[Cell]], index: int) -> bool:
    return any(row[index].refs for row in cells if index < len(row))


def format_value(value: Any, fmt: str, scale: float = 1.0) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise EcoAccError(f"report: cited value {value!r} is not a number")
    scaled = value * scale if scale != 1.0 else value
    return format(scaled, fmt)


def resolve_pointer(document: Any, pointer: str) -> Any:
    """RFC 6901: ``/rows/3/km_per_kWh``; ``~1`` is ``/`` and ``~0`` is ``~`` in a key."""
    node = document
    for token in pointer.split("/")[1:] if pointer else []:
        key = token.replace("~1", "/").replace("~0", "~")
        try:
            node = node[int(key)] if isinstance(node, list) else node[key]
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise EcoAccError(f"report: no value at {pointer}") from exc
    return node


def pointer(*keys: str | int) -> str:
    """The JSON pointer of a key path."""
    return "".join("/" + str(k).replace("~", "~0").replace("/", "~1") for k in keys)


def check_sources(folder: Path, sources: dict[str, Any]) -> list[str]:
    """Every cited value re-read and re-formatted; the mismatches (empty: all traceable)."""
    ledger = Ledger(Path(folder))
    problems = []
    for t, table in enumerate(sources["tables"]):
        for row in table["rows"]:
            for cell in row:
                values = [
                    format_value(ledger.get(r["file"], r["pointer"]), r["fmt"], r["scale"])
                    for r in cell["refs"]
                ]
                text = cell["template"].format(*values) if cell["refs"] else cell["text"]
                if text != cell["text"] or (not cell["refs"] and NUMBER.search(text)):
                    problems.append(f"table {t}: {cell['text']!r} (sources give {text!r})")
    return problems
