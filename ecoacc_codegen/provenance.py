"""Hashes that say what a result was computed from: parts, files and the toolkit itself."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from . import __version__
from .resources import dbc_path, package_dir, templates_dir


def digest(*parts: Any) -> str:
    """SHA-256 over JSON-encoded parts."""
    h = hashlib.sha256()
    for part in parts:
        h.update(json.dumps(part, sort_keys=True, default=str).encode())
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def toolkit_hash() -> str:
    """The toolkit's own inputs to every result: its code, templates, DBC and package data.

    The report's code is left out: the report stage runs every time anyway."""
    package = package_dir()
    skip = {"__pycache__", "report"}
    files = sorted(
        p
        for p in package.rglob("*")
        if p.is_file() and not skip & set(p.relative_to(package).parts)
    )
    files += sorted(p for p in templates_dir().rglob("*") if p.is_file())
    files.append(dbc_path())
    return digest(__version__, [(p.name, file_sha256(p)) for p in files])
