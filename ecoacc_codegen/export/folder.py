"""Whose export a folder holds: the manifest's record of the configuration, the default
export folder of a configuration and the check before an export replaces a folder."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ..config import DEFAULTS_NAME, Config, config_hash, config_name
from ..errors import EcoAccError

#: The export folder of the default configuration (a checkout's committed export).
DEFAULT_EXPORT_FOLDER = Path("generated")


def default_export_folder(config: Config) -> Path:
    """``generated`` for the defaults, ``generated-<file stem>`` for a config file,
    ``generated-<hash>`` for a config without a file (all relative to the working folder)."""
    name = config_name(config)
    if name == DEFAULTS_NAME:
        return DEFAULT_EXPORT_FOLDER
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(name).stem).strip(".-") if name else ""
    return Path(f"{DEFAULT_EXPORT_FOLDER}-{stem or config_hash(config)[:12]}")


def config_record(config: Config) -> dict[str, Any]:
    """The manifest's ``config``: the configuration's name and hash (see :mod:`..config`)."""
    return {"name": config_name(config), "sha256": config_hash(config)}


def check_export_folder(out_dir: Path, config: Config, force: bool) -> str | None:
    """What ``out_dir`` holds that an export of ``config`` would replace (None: nothing, an
    empty folder or this configuration's own export; the same name or the same hash is the
    same configuration); refused in one line unless ``force``."""
    holds = _folder_holds(Path(out_dir), config_record(config))
    if holds is not None and not force:
        raise EcoAccError(
            f"{out_dir}/ holds {holds}; this export is of "
            f"{_describe_config(config_record(config))}: choose another output folder, or "
            "--force to replace it"
        )
    return holds


def _folder_holds(out_dir: Path, ours: dict[str, Any]) -> str | None:
    if not out_dir.exists() or (out_dir.is_dir() and not any(out_dir.iterdir())):
        return None
    if not out_dir.is_dir():
        return "a file, not an export folder"
    path = out_dir / "manifest.json"
    if not path.is_file():
        return "files that are no export (no manifest.json)"
    try:
        record = json.loads(path.read_text(encoding="utf-8")).get("config")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return "an export with an unreadable manifest.json"
    if not isinstance(record, dict):
        return "an export that does not record its configuration (an older toolkit's)"
    same_name = record.get("name") is not None and record.get("name") == ours["name"]
    if same_name or record.get("sha256") == ours["sha256"]:
        return None
    return f"the export of {_describe_config(record)}"


def _describe_config(record: dict[str, Any]) -> str:
    """``my_car.toml (config 1a2b3c4d5e6f)``, ``the defaults`` or ``config 1a2b3c4d5e6f``."""
    name, digest = record.get("name"), str(record.get("sha256"))[:12]
    if name == DEFAULTS_NAME:
        return "the defaults"
    return f"{name} (config {digest})" if name else f"config {digest}"
