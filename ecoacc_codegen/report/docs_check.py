"""Figures in the documentation against their sources.

A page marks a figure it repeats from a result file as a generated block::

    <!-- generated: docs/results_files/results.json keys=ratio_vs_front_pct -->
    | DP-II, for comparison | 112.0 | 132.5 | 121.0 |
    <!-- end generated -->

The sources are JSON files, relative to the repository root; ``keys=`` (optional) limits
them to the values under those keys, ``scale=`` multiplies the values. Every number in the
block must be one of the sources' values as printed (its decimals, its sign, thousands
commas). Outside a block, a page names no row of the main job's headline (a policy's three
ratios under one protocol, ``112.0 / 132.5 / 121.0``) but links to it, except as the default
point of a study's own sweep, marked ``(default)`` on its line. The README's results block
must equal the headline rendered from the committed
sources (:func:`~.readme.headline_from_sources`), and a README table number outside such a
block fails: the README's tables have a source or a link to the page that has them.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import EcoAccError
from .readme import (
    MAIN_BLOCK,
    README_BLOCKS,
    RESULTS_FILE,
    SOURCES_DIR,
    has_block,
    headline_from_sources,
    markers,
    readme_headline,
    sources_dir,
)

BLOCK = re.compile(
    r"<!-- generated: (?P<spec>[^>]*?) -->\n(?P<body>.*?)<!-- end generated -->", re.S
)
#: A figure: not part of a name (``dp1``, ``x86-64``), possibly at the end of a sentence.
FIGURE = re.compile(r"(?<![\w.\-])[-+]?\d(?:[\d,]*\d)?(?:\.\d+)?(?!\w|\.\d)")
#: Inline code and link targets: names and paths, not figures.
NOT_FIGURES = re.compile(r"`[^`]*`|\]\([^)]*\)")
#: The headline table of docs/results.md (the report as a page).
RESULTS_PAGE = Path("docs") / "results.md"


@dataclass(frozen=True)
class Block:
    """One generated block of a page: its sources, options and text."""

    page: Path
    line: int
    sources: tuple[str, ...]
    keys: frozenset[str]
    scale: float
    body: str


def blocks(page: Path) -> list[Block]:
    """The generated blocks of a Markdown page."""
    text = page.read_text(encoding="utf-8")
    found = []
    for match in BLOCK.finditer(text):
        sources, options = [], {}
        for token in match["spec"].split():
            name, sep, value = token.partition("=")
            if sep:
                options[name] = value
            else:
                sources.append(token)
        unknown = set(options) - {"keys", "scale"}
        line = text.count("\n", 0, match.start()) + 1
        if not sources or unknown:
            raise EcoAccError(f"{page}:{line}: generated block needs sources (and keys=, scale=)")
        keys = frozenset(k for k in options.get("keys", "").split(",") if k)
        scale = float(options.get("scale", "1"))
        found.append(Block(page, line, tuple(sources), keys, scale, match["body"]))
    return found


def figures(text: str) -> list[str]:
    """The numbers of a text, inline code and link targets left out."""
    return [m.group(0) for m in FIGURE.finditer(NOT_FIGURES.sub(" ", text))]


def leaves(document: Any, keys: frozenset[str], key: str = "") -> Iterator[float]:
    """Every number of a JSON document (under one of ``keys``, if given)."""
    if isinstance(document, dict):
        for k, v in document.items():
            yield from leaves(v, keys, k if k in keys or not keys else key)
    elif isinstance(document, list):
        for v in document:
            yield from leaves(v, keys, key)
    elif (
        isinstance(document, int | float)
        and not isinstance(document, bool)
        and (not keys or key in keys)
    ):
        yield document


def printed(figure: str) -> tuple[str, str]:
    """A figure as the format spec that prints it and its text without thousands commas."""
    plain = figure.replace(",", "")
    decimals = len(plain.split(".")[1]) if "." in plain else 0
    return ("+" if plain.startswith("+") else "") + f".{decimals}f", plain


def check_block(block: Block, root: Path) -> list[str]:
    """The figures of a block that none of its sources has."""
    values: list[float] = []
    for source in block.sources:
        path = root / source
        if not path.is_file():
            return [f"{block.page}:{block.line}: source {source} missing"]
        document = json.loads(path.read_text(encoding="utf-8"))
        values += [v * block.scale for v in leaves(document, block.keys)]
    problems = []
    for figure in figures(block.body):
        spec, plain = printed(figure)
        if not any(format(v, spec) == plain for v in values):
            where = ", ".join(block.sources)
            problems.append(f"{block.page}:{block.line}: {figure} is not in {where}")
    return problems


def check_page(page: Path, root: Path) -> list[str]:
    """Every generated block of a page against its sources."""
    return [p for block in blocks(page) for p in check_block(block, root)]


def check_readme(readme: Path, root: Path) -> list[str]:
    """The results block against the committed sources, the generated blocks, and no table
    number outside a block."""
    problems = check_page(readme, root)
    for block in README_BLOCKS:
        if block != MAIN_BLOCK and not has_block(readme, block):
            continue
        try:
            rendered = headline_from_sources(root, block)
        except EcoAccError as exc:
            return [*problems, f"{readme}: the {block} block's sources: {exc}"]
        if readme_headline(readme, block) != rendered:
            option = "" if block == MAIN_BLOCK else f" --readme-block {block}"
            problems.append(
                f"{readme}: the {block} block differs from the headline of its sources "
                f"({sources_dir(block)}/, the paper's table, the seed summary); run "
                f"'ecoacc report --out RESULTS --readme README.md{option}'"
            )
    for number, line in _table_lines_outside_blocks(readme):
        found = figures(line)
        if found:
            problems.append(f"{readme}:{number}: table figure {found[0]} has no source block")
    return problems


def check_results_page(page: Path, root: Path) -> list[str]:
    """Every row of the page's headline table is a row the committed sources give."""
    rendered = set(headline_from_sources(root).splitlines())
    text = page.read_text(encoding="utf-8")
    section = text.split("## Headline", 1)[-1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return [
        f"{page}: headline row not in its sources: {row}" for row in rows if row not in rendered
    ]


def headline_rows(root: Path) -> dict[str, str]:
    """``"a / b / c"`` (the three cycles' ratios, .1f) -> which headline row, from the
    committed results."""
    rows = json.loads((root / SOURCES_DIR / RESULTS_FILE).read_text(encoding="utf-8"))
    ratios: dict[tuple[str, str], list[float]] = {}
    for row in rows:  # in the run's cycle order
        if row["policy"] != "front" and row.get("ratio_vs_front_pct") is not None:
            ratios.setdefault((row["policy"], row["protocol"]), []).append(
                row["ratio_vs_front_pct"]
            )
    return {
        " / ".join(f"{v:.1f}" for v in values): f"{policy} ({protocol})"
        for (policy, protocol), values in ratios.items()
        if len(values) > 1
    }


def headline_repeats(page: Path, rows: dict[str, str]) -> list[str]:
    """Lines outside generated blocks that restate a headline row (not a sweep's default)."""
    text = BLOCK.sub(lambda m: "\n" * m.group(0).count("\n"), page.read_text(encoding="utf-8"))
    problems = []
    for number, line in enumerate(text.splitlines(), 1):
        for triple, row in rows.items():
            if triple in line and "(default)" not in line:
                problems.append(
                    f"{page}:{number}: restates the headline's {row} row ({triple}): link to "
                    "README.md#results or put it in a generated block"
                )
    return problems


def check_docs(root: Path) -> list[str]:
    """The README and every page under ``docs/``."""
    problems = check_readme(root / "README.md", root)
    rows = headline_rows(root)
    for page in sorted((root / "docs").rglob("*.md")):
        problems += check_page(page, root)
        if page != root / RESULTS_PAGE:
            problems += headline_repeats(page, rows)
    if (root / RESULTS_PAGE).is_file():
        problems += check_results_page(root / RESULTS_PAGE, root)
    return problems


def _table_lines_outside_blocks(page: Path) -> Iterator[tuple[int, str]]:
    inside = False
    starts = tuple(markers(b)[0] for b in README_BLOCKS)
    ends = tuple(markers(b)[1] for b in README_BLOCKS)
    for number, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith((*starts, "<!-- generated:")):
            inside = True
        elif line.startswith((*ends, "<!-- end generated -->")):
            inside = False
        elif not inside and line.startswith("|"):
            yield number, line
