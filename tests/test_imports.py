"""Function-level imports only defer a heavy dependency, and say so.

The layer contract (import-linter, in the test command) sees every import, but an import
inside a function still hides load order and cycles from a reader. The rule of
docs/design.md: a function-level import carries a ``# deferred:`` comment (on its line or
on the line above its group of imports) naming what it keeps off the import path.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ecoacc_codegen"
MARK = "# deferred:"


def function_level_imports(source: str) -> list[ast.stmt]:
    """The import statements inside any function of ``source``."""
    found: dict[int, ast.stmt] = {}
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            for sub in ast.walk(node):
                if isinstance(sub, ast.Import | ast.ImportFrom):
                    found[sub.lineno] = sub
    return [found[k] for k in sorted(found)]


def unjustified(source: str) -> list[int]:
    """Line numbers of function-level imports without a ``# deferred:`` comment."""
    lines = source.splitlines()
    imports = function_level_imports(source)
    import_lines = {n: i for i in imports for n in range(i.lineno, i.end_lineno + 1)}
    missing = []
    for node in imports:
        top = node
        while top.lineno - 1 in import_lines:  # climb to the first import of this group
            top = import_lines[top.lineno - 1]
        marked = (lines[n - 1] for n in (node.lineno, top.lineno, top.lineno - 1))
        if not any(MARK in line for line in marked):
            missing.append(node.lineno)
    return missing


def test_the_rule_sees_an_unmarked_import_and_accepts_a_marked_group():
    source = (
        "def f():\n"
        "    import json\n"
        "\n"
        "def g():\n"
        "    # deferred: torch\n"
        "    import torch\n"
        "    from torch import nn\n"
        "\n"
        "def h():\n"
        "    import os  # deferred: os\n"
        "    import sys\n"
        "\n"
        "    import re\n"
    )
    assert unjustified(source) == [2, 13]


@pytest.mark.parametrize(
    "module", sorted(p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py"))
)
def test_function_level_imports_are_marked_deferred(module):
    lines = unjustified((PACKAGE / module).read_text())
    assert not lines, f"{module}: function-level imports without '{MARK}' at lines {lines}"
