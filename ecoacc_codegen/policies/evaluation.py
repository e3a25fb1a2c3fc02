"""Evaluate named policies on drive cycles: one row of figures per (policy, cycle, protocol).

Every (cycle, protocol)'s front-vehicle run is computed once and is the
reference for ``ratio_vs_front_pct``; the oracle's run, likewise, for
``oracle_gain_share``: the share of the oracle's saving a controller achieves,
``(c_front - c) / (c_front - c_oracle)`` with ``c`` the consumption in kWh/km
(per km, so that a host ending far behind gains nothing by it).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import Config
from ..cycles import DriveCycle, load_cycle
from ..model import Models, build_models
from ..progress import progress_bar
from ..simulation.metrics import oracle_gain_share, ratio_vs_front_pct
from ..simulation.simulator import EvalProtocol, SimResult, simulate, simulate_front
from .registry import FRONT, ORACLE, PolicyContext, check_policy_names, make_policy

#: The keys every result row starts with (the JSON contract of ``ecoacc evaluate``).
HEADLINE_KEYS = (
    "policy",
    "cycle",
    "protocol",
    "distance_m",
    "energy_kWh",
    "model_energy_kWh",
    "km_per_kWh",
    "ratio_vs_front_pct",
    "oracle_gain_share",
    "min_gap_m",
    "max_gap_m",
    "collisions",
    "gap_violations",
    "margin_violations",
)


@dataclass
class Evaluation:
    """The runs of one evaluation and their result rows (same order), and notes on the
    front vehicle's runs (one line per cycle whose trace it could not follow)."""

    runs: list[SimResult]
    rows: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)


@dataclass
class _References:
    front: SimResult
    oracle: SimResult | None


def evaluate(
    policies: Sequence[str],
    cycles: Sequence[str | DriveCycle],
    protocols: Iterable[str],
    config: Config,
    models: Models | None = None,
    progress: bool = True,
    artifacts_dir: str | Path = "artifacts",
    with_oracle: bool = True,
) -> Evaluation:
    """Run every policy on every cycle under every protocol."""
    check_policy_names(list(policies))
    models = models or build_models(config)
    loaded = [c if isinstance(c, DriveCycle) else load_cycle(c) for c in cycles]
    jobs = [(c, EvalProtocol(p), name) for c in loaded for p in protocols for name in policies]
    runs, rows, notes = [], [], []
    refs: dict[tuple[str, str], _References] = {}

    def run_named(name: str, cycle: DriveCycle, protocol: EvalProtocol) -> SimResult:
        context = PolicyContext(
            models, config, cycle, protocol.value, Path(artifacts_dir), progress
        )
        return simulate(make_policy(name, context), cycle, models, config, protocol)

    for cycle, protocol, name in progress_bar(
        jobs, desc="evaluate", unit="run", disable=not progress
    ):
        key = (cycle.source, protocol.value)
        if key not in refs:
            front = simulate_front(cycle, models, config, protocol)
            wants_oracle = with_oracle or ORACLE in policies
            oracle = run_named(ORACLE, cycle, protocol) if wants_oracle else None
            refs[key] = _References(front, oracle)
            note = trace_note(front)
            if note and note not in notes:
                notes.append(note)
        ref = refs[key]
        if name == FRONT:
            run = ref.front
        elif name == ORACLE and ref.oracle is not None:
            run = ref.oracle
        else:
            run = run_named(name, cycle, protocol)
        runs.append(run)
        rows.append(result_row(run, ref.front, ref.oracle))
    return Evaluation(runs, rows, notes)


def trace_note(front: SimResult) -> str | None:
    """One line on a front run that fell short of its trace, ``None`` if it followed it."""
    m = front.metrics
    steps = m.get("trace_deficit_steps")
    if not steps:
        return None
    return (
        f"the front vehicle cannot follow the trace of {front.cycle} (torque or speed limits): "
        f"{steps} steps below it, at most {m['trace_max_speed_deficit_mps']:.2f} m/s, "
        f"{m['trace_distance_short_m']:.2f} m short at the end"
    )


def result_row(run: SimResult, front: SimResult, oracle: SimResult | None = None) -> dict[str, Any]:
    """The JSON row of a run: headline keys first, then every other metric."""
    metrics = dict(run.metrics)
    metrics["ratio_vs_front_pct"] = ratio_vs_front_pct(run.metrics, front.metrics)
    metrics["oracle_gain_share"] = (
        oracle_gain_share(run.metrics, front.metrics, oracle.metrics)
        if oracle is not None
        else None
    )
    row: dict[str, Any] = {"policy": run.policy, "cycle": run.cycle, "protocol": run.protocol}
    row.update({key: metrics.pop(key, None) for key in HEADLINE_KEYS[3:]})
    row.update(metrics)
    return row
