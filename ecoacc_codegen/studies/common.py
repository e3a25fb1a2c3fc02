"""What the studies over a family of configs share: the policies they drive, a config with
a few keys changed, and a per-member result file reused while its inputs are unchanged."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..config import Config, config_from_mapping, config_to_toml
from ..policies import PolicyKind, names_of

#: Policies of a study: the references, the baseline and the controllers under test.
STUDY_POLICIES = ("front", "idm", "dp1", "dp2", "oracle")
CONTROLLERS = names_of(PolicyKind.TABLE_LOOKAHEAD)
#: The row keys a study keeps of an evaluation's result rows.
ROW_KEYS = (
    "policy",
    "cycle",
    "protocol",
    "km_per_kWh",
    "ratio_vs_front_pct",
    "oracle_gain_share",
    "max_gap_m",
    "min_gap_m",
    "collisions",
    "gap_violations",
    "margin_violations",
    "trip_completed",
)


def as_mapping(config: Config) -> dict[str, dict[str, Any]]:
    """The config as a TOML mapping (section -> key -> value)."""
    return tomllib.loads(config_to_toml(config))


def with_overrides(base: Config, overrides: Mapping[str, Mapping[str, Any]], source: str) -> Config:
    """``base`` with the keys of ``overrides`` (section -> key -> value) changed."""
    merged = as_mapping(base)
    for section, values in overrides.items():
        merged.setdefault(section, {}).update(values)
    return config_from_mapping(merged, source=source)


def study_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The :data:`ROW_KEYS` of each evaluation row."""
    return [{k: row.get(k) for k in ROW_KEYS} for row in rows]


def read_cached(path: Path, key: str) -> dict[str, Any] | None:
    """The member's saved result without its key, or ``None`` (absent, or other inputs)."""
    if not path.is_file():
        return None
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.pop("key", None) != key:
        return None
    return data
