"""The export's symbol prefix: every external symbol, macro, type and file of an export
starts with it (default ``ecoacc``), so two exports link into one program.

The templates write the prefix themselves (``{{ pre }}_`` and ``{{ PRE }}_``, see
:mod:`.render`); the toolkit's own name in comments (``ecoacc_codegen``) is no symbol and
stays in every export.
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


def check_prefix(prefix: str) -> str:
    """The prefix if it is a usable C identifier: lower case, 1-24 characters, a letter first."""
    if not _IDENTIFIER.match(prefix) or prefix.rstrip("_") != prefix or prefix in _RESERVED:
        raise EcoAccError(
            f"--prefix must be a lower-case C identifier of 1-24 characters that starts with "
            f"a letter, does not end with '_' and is not reserved, not '{prefix}'"
        )
    return prefix


def prefixed_path(path: str, prefix: str) -> str:
    """An export file's path with its name's default prefix renamed."""
    folder, _, name = path.rpartition("/")
    if name.startswith(f"{DEFAULT_PREFIX}_"):
        name = f"{prefix}_{name.removeprefix(f'{DEFAULT_PREFIX}_')}"
    return f"{folder}/{name}" if folder else name


def default_path(path: str, prefix: str) -> str:
    """An export file's path as the default prefix names it (the export plan's name)."""
    folder, _, name = path.rpartition("/")
    if name.startswith(f"{prefix}_"):
        name = f"{DEFAULT_PREFIX}_{name.removeprefix(f'{prefix}_')}"
    return f"{folder}/{name}" if folder else name


def with_macro_prefix(text: str, prefix: str) -> str:
    """``text`` (a comment from outside the templates: a step signal's doc, the DBC's
    comments) with the default prefix's macros (``ECOACC_*``) named by ``prefix``'s."""
    return text.replace(f"{DEFAULT_PREFIX.upper()}_", f"{prefix.upper()}_")
