"""The paper's own figures (Kim & Kim, Table "Comparisons of energy efficiency"), for comparison.

They live in ``data/paper_results.json`` (package data) so that a report can cite the file its
reference numbers come from. Ratios in % of the front vehicle's km/kWh, CarMaker plant, paper
protocol.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any


def paper_results_path() -> Path:
    """The package-data file with the paper's table."""
    return Path(str(resources.files("ecoacc_codegen") / "data" / "paper_results.json"))


@cache
def paper_results() -> dict[str, Any]:
    """``{"source": ..., "cycles": {cycle: {car: {distance_m, km_per_kWh, ratio_pct}}}}``."""
    return json.loads(paper_results_path().read_text(encoding="utf-8"))
