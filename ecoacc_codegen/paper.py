"""The paper's own figures (Kim & Kim, Table "Comparisons of energy efficiency"), for comparison.

Ratios in % of the front vehicle's km/kWh, CarMaker plant, paper protocol.
"""

from __future__ import annotations

PAPER_RATIOS_PCT: dict[str, dict[str, float]] = {
    "dp1": {"hwfet": 102.5, "us06": 119.1, "wltc3b": 106.1},
    "dp2": {"hwfet": 102.7, "us06": 119.6, "wltc3b": 106.1},
    "adp": {"hwfet": 103.1, "us06": 113.3, "wltc3b": 110.7},
    "dqn": {"hwfet": 104.3, "us06": 124.3, "wltc3b": 113.2},
    "ddpg": {"hwfet": 104.8, "us06": 124.7, "wltc3b": 113.9},
}
