"""The export's symbol prefix: every external symbol, macro, type and file of an export
starts with it (default ``ecoacc``), so two exports link into one program.

The templates write ``ecoacc_`` / ``ECOACC_`` for everything external; an export with
another prefix renames exactly those (and ``libecoacc``), nothing else: the toolkit's own
name in comments (``ecoacc_codegen``) stays, and no ``ecoacc_`` may be left (checked).
"""

from __future__ import annotations

import re

from ..errors import EcoAccError

DEFAULT_PREFIX = "ecoacc"
_IDENTIFIER = re.compile(r"[a-z][a-z0-9_]{0,23}\Z")
#: C keywords and the prefixes the export itself uses for its internal names
_RESERVED = {
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double",
    "else", "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long",
    "register", "restrict", "return", "short", "signed", "sizeof", "static", "struct",
    "switch", "typedef", "union", "unsigned", "void", "volatile", "while",
    "ecu", "fmi2", "fmi3", "fuzz", "main",
}  # fmt: skip
_LOWER = re.compile(r"\becoacc_(?!codegen)")
_UPPER = re.compile(r"\bECOACC_")
_LIBRARY = re.compile(r"\blibecoacc\b")


def check_prefix(prefix: str) -> str:
    """The prefix if it is a usable C identifier: lower case, 1-24 characters, a letter first."""
    if not _IDENTIFIER.match(prefix) or prefix.rstrip("_") != prefix or prefix in _RESERVED:
        raise EcoAccError(
            f"--prefix must be a lower-case C identifier of 1-24 characters that starts with "
            f"a letter, does not end with '_' and is not reserved, not '{prefix}'"
        )
    return prefix


def prefixed_text(text: str, prefix: str) -> str:
    """``text`` with the default prefix's symbols, macros and library name renamed."""
    if prefix == DEFAULT_PREFIX:
        return text
    text = _LOWER.sub(f"{prefix}_", text)
    text = _UPPER.sub(f"{prefix.upper()}_", text)
    text = _LIBRARY.sub(f"lib{prefix}", text)
    if _LOWER.search(text) or _UPPER.search(text):
        raise EcoAccError("internal: a default-prefix symbol is left after renaming")
    return text


def prefixed_path(path: str, prefix: str) -> str:
    """An export file's path with its name's default prefix renamed."""
    folder, _, name = path.rpartition("/")
    if name.startswith(f"{DEFAULT_PREFIX}_"):
        name = f"{prefix}_{name.removeprefix(f'{DEFAULT_PREFIX}_')}"
    return f"{folder}/{name}" if folder else name
