"""Scenarios run for several controllers: the Python policies and, beside them, the exported C
step functions (software in the loop); the shipped suite and its table."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import Config, config_hash
from ..errors import EcoAccError
from ..fileio import write_json_atomic
from ..model import Models, build_models
from ..policies import (
    ORACLE,
    REGISTRY,
    PolicyContext,
    PolicyKind,
    check_policy_names,
    make_policy,
    names_of,
)
from ..simulation.policy import MotorBrake, Observation, Policy
from .runner import ScenarioRun, constraints_knowing_delays, run_scenario
from .spec import Scenario, load_scenario, scenario_file

_log = logging.getLogger(__name__)

#: Controllers a scenario can drive: every follower but the oracle (it needs the future).
SCENARIO_POLICIES = tuple(
    name for name, spec in REGISTRY.items() if spec.build is not None and name != ORACLE
)
#: The suite's controllers by default (the learned ones where their model loads).
DEFAULT_POLICIES = (
    "idm",
    "dp1",
    "dp2",
    *names_of(PolicyKind.VALUE_NETWORK, PolicyKind.POLICY_NETWORK),
)


class CStepPolicy:
    """An exported C step function as a controller that takes the target's validity."""

    def __init__(self, name: str, step_function) -> None:
        self.name, self.step_function = name, step_function

    def reset(self) -> None:
        self.step_function.reset()

    def act(self, obs: Observation) -> MotorBrake:
        return self.act_measured(obs, True)

    def act_measured(self, obs: Observation, valid: bool) -> MotorBrake:
        motor, brake, _ = self.step_function.step(
            obs.gap_m, obs.speed_mps, obs.front_speed_mps, int(valid)
        )
        return MotorBrake(motor, brake)


def learned_missing(name: str, config: Config, models: Models, cycle: str, artifacts: Path) -> bool:
    """Whether a learned policy's model for this cycle is not there (DP tables are solved
    on demand, so they are never missing)."""
    artefact = REGISTRY[name].artefact
    if artefact is None:
        return False
    sets = artefact.training_sets(config, [cycle])
    return any(artefact.find(config, models, s, artifacts) is None for s in sets)


@dataclass
class SuiteOutcome:
    """Every (scenario, controller) run and the notes on what was left out."""

    runs: list[ScenarioRun] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


class _Controllers:
    """Python policies built once per (name, cycle) and reset between scenarios."""

    def __init__(self, config: Config, models: Models, artifacts: Path) -> None:
        self.config, self.models, self.artifacts = config, models, artifacts
        self.built: dict[tuple[str, str], Policy] = {}

    def get(self, name: str, scenario: Scenario) -> Policy:
        layer = constraints_knowing_delays(self.config.constraints, scenario)
        key = (name, scenario.trace.name, layer)
        if key not in self.built:
            context = PolicyContext(
                self.models, self.config, scenario.trace, "paper", self.artifacts, progress=False
            )
            self.built[key] = make_policy(name, context, layer)
        return self.built[key]


def run_suite(
    scenarios: Sequence[Scenario],
    names: Sequence[str],
    config: Config,
    artifacts: Path,
    c_export: Path | None = None,
    skip_missing: bool = False,
    on_run: Callable[[ScenarioRun], None] | None = None,
) -> SuiteOutcome:
    """Every scenario for every named controller (and, with ``c_export``, every exported C
    step function among them); ``skip_missing`` leaves out a learned policy without a model
    (with a note) instead of training it."""
    check_policy_names(list(names), SCENARIO_POLICIES)
    models = build_models(config)
    outcome = SuiteOutcome()
    kept = list(names)
    if skip_missing:
        probe = scenarios[0].trace.name if scenarios else "hwfet"
        for name in names:
            if learned_missing(name, config, models, probe, Path(artifacts)):
                kept.remove(name)
                outcome.notes.append(
                    f"{name}: left out, no model for these settings "
                    f"(train one: {REGISTRY[name].artefact.train_command})"
                )
    c_policies = _c_policies(kept, c_export, config, outcome) if c_export is not None else {}
    controllers = _Controllers(config, models, Path(artifacts))
    for scenario in scenarios:
        for name in kept:
            _log.info("scenario %s: %s", scenario.name, name)
            runs = [run_scenario(controllers.get(name, scenario), scenario, models, config)]
            if name in c_policies:
                runs.append(run_scenario(c_policies[name], scenario, models, config, "c"))
            for run in runs:
                outcome.runs.append(run)
                if on_run is not None:
                    on_run(run)
    return outcome


def _c_policies(
    names: Sequence[str], c_export: Path, config: Config, outcome: SuiteOutcome
) -> dict[str, Any]:
    # deferred: casadi, jinja2, cantools and numba behind the export's components
    from ..verify.cbinding import ExportedC

    if not (Path(c_export) / "manifest.json").is_file():
        raise EcoAccError(f"{c_export}: no export here (no manifest.json; run ecoacc-export)")
    exported = ExportedC(Path(c_export))
    made_for = exported.manifest.get("config", {})
    if made_for.get("sha256") != config_hash(config):
        outcome.notes.append(
            f"{c_export} was exported for another config ({made_for.get('name', '?')}): its C "
            "rows run that config's controllers on this config's plant"
        )
    found = {}
    for name in names:
        if name in exported.policies:
            found[name] = CStepPolicy(name, exported.step_function(name))
        else:
            outcome.notes.append(f"{name}: no exported C step function in {c_export}")
    return found


def load_scenarios(paths: Sequence[str | Path]) -> list[Scenario]:
    """Scenario files (or shipped scenarios by stem), each checked (the first bad one stops
    the run)."""
    return [load_scenario(scenario_file(p)) for p in paths]


# --- output ----------------------------------------------------------------------

TABLE_COLUMNS = (
    "scenario",
    "policy",
    "collision",
    "avoidable",
    "min TTC [s]",
    "min time gap [s]",
    "max decel [m/s²]",
    "no target [s]",
)


def _number(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def verdict_text(value: bool | None) -> str:
    """A scenario's avoidability as the tables print it."""
    return {True: "yes", False: "no", None: "unknown"}[value]


def run_label(policy: str, runner: str) -> str:
    """A run's column: the policy, and "(C)" for its exported step function."""
    return policy if runner == "python" else f"{policy} (C)"


def table_row(run: ScenarioRun) -> list[str]:
    """One run's cells in :data:`TABLE_COLUMNS`' order."""
    m = run.metrics
    collision = "no"
    if m["collision"]:
        collision = f"yes at {m['collision_time_s']:g} s ({m['impact_speed_mps']:.2f} m/s)"
    return [
        run.scenario,
        run_label(run.policy, run.runner),
        collision,
        verdict_text(m["avoidable"]),
        _number(m["min_ttc_s"]),
        _number(m["min_time_gap_s"]),
        _number(m.get("max_decel_mps2")),
        _number(m["time_without_target_s"], 0),
    ]


def markdown_table(runs: Sequence[ScenarioRun]) -> str:
    """The suite's table as Markdown."""
    lines = [
        "| " + " | ".join(TABLE_COLUMNS) + " |",
        "| " + " | ".join(["---"] * len(TABLE_COLUMNS)) + " |",
    ]
    lines += ["| " + " | ".join(table_row(run)) + " |" for run in runs]
    return "\n".join(lines)


def avoidable_collisions(runs: Sequence[ScenarioRun]) -> list[ScenarioRun]:
    """The runs that collided where the physics allowed avoiding it."""
    return [r for r in runs if r.metrics["collision"] and r.metrics["avoidable"] is True]


def summary_lines(outcome: SuiteOutcome) -> list[str]:
    """How many runs collided, and which avoidable ones did, per controller."""
    runs = outcome.runs
    lines = [f"{len(runs)} runs, {sum(r.metrics['collision'] for r in runs)} with a collision"]
    bad = avoidable_collisions(runs)
    if bad:
        lines.append(
            "avoidable, yet collided: "
            + ", ".join(f"{run_label(r.policy, r.runner)} in {r.scenario}" for r in bad)
        )
    else:
        lines.append("no collision in any scenario the physics allows avoiding")
    return lines + [f"note: {n}" for n in outcome.notes]


def _ttc_cell(run: ScenarioRun) -> str:
    m = run.metrics
    if m["collision"]:
        return f"**hit {m['impact_speed_mps']:.1f}**"
    ttc = m["min_ttc_s"]
    return "-" if ttc is None or not math.isfinite(ttc) else f"{ttc:.1f}"


def ttc_matrix(runs: Sequence[ScenarioRun]) -> str:
    """Scenario x controller, each cell the smallest TTC [s] ("-": never closing in) or
    **hit v** (a collision at closing speed v [m/s]), beside the scenario's verdict."""
    columns = list(dict.fromkeys(run_label(r.policy, r.runner) for r in runs))
    cells: dict[str, dict[str, str]] = {}
    verdicts: dict[str, str] = {}
    for run in runs:
        cells.setdefault(run.scenario, {})[run_label(run.policy, run.runner)] = _ttc_cell(run)
        verdicts[run.scenario] = verdict_text(run.metrics["avoidable"])
    lines = [
        "| scenario | avoidable | " + " | ".join(columns) + " |",
        "| --- | --- | " + " | ".join(["---:"] * len(columns)) + " |",
    ]
    for name in sorted(cells):
        row = [cells[name].get(c, "") for c in columns]
        lines.append(f"| {name} | {verdicts[name]} | " + " | ".join(row) + " |")
    return "\n".join(lines)


#: A cycle as a scenario with exact measurements, and with radar-like noise (shipped pairs).
EXACT_PREFIX, NOISY_PREFIX = "cycle_", "noise_radar_"


def noise_cost_table(runs: Sequence[ScenarioRun]) -> str | None:
    """What radar-like noise costs each controller: km/kWh exact / noisy for every cycle run
    both as ``cycle_<name>`` and ``noise_radar_<name>``, collisions over both, the noisy
    runs' smallest TTC and their capped steps; None without such a pair."""
    by_key = {(r.scenario, run_label(r.policy, r.runner)): r.metrics for r in runs}
    scenarios = {scenario for scenario, _ in by_key}
    cycles = sorted(
        s.removeprefix(EXACT_PREFIX)
        for s in scenarios
        if s.startswith(EXACT_PREFIX) and NOISY_PREFIX + s.removeprefix(EXACT_PREFIX) in scenarios
    )
    if not cycles:
        return None
    labels = list(dict.fromkeys(label for s, label in by_key if s.startswith(EXACT_PREFIX)))
    km_per_kwh_heads = [f"{cycles[0]} exact / noisy [km/kWh]", *cycles[1:]]
    lines = [
        "| controller | " + " | ".join(km_per_kwh_heads) + " | collisions | "
        f"smallest TTC, noisy [s] | capped steps, noisy ({' / '.join(cycles)}) |",
        "| --- |" + " ---: |" * (len(cycles) + 3),
    ]
    for label in labels:
        pairs = [
            (by_key[(EXACT_PREFIX + c, label)], by_key[(NOISY_PREFIX + c, label)]) for c in cycles
        ]
        km_per_kwh = " | ".join(f"{a['km_per_kWh']:.3f} / {b['km_per_kWh']:.3f}" for a, b in pairs)
        collisions = sum(int(a["collision"]) + int(b["collision"]) for a, b in pairs)
        ttcs = [b["min_ttc_s"] for _, b in pairs if b["min_ttc_s"] is not None]
        ttc = f"{min(ttcs):.1f}" if ttcs else "-"
        capped = " / ".join(str(b["safety_interventions"]) for _, b in pairs)
        lines.append(f"| {label} | {km_per_kwh} | {collisions} | {ttc} | {capped} |")
    return "\n".join(lines)


def write_suite(outcome: SuiteOutcome, out_dir: Path) -> dict[str, Path]:
    """``scenarios.json`` (every run's figures), ``scenarios.md`` (the table),
    ``scenarios_ttc.md`` (the smallest TTC or the collision, scenario by controller) and,
    where the runs hold exact and noisy cycles, ``scenarios_noise.md``
    (:func:`noise_cost_table`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = {
        "runs": [
            {"scenario": r.scenario, "policy": r.policy, "runner": r.runner, **r.metrics}
            for r in outcome.runs
        ],
        "notes": outcome.notes,
    }
    table = out_dir / "scenarios.md"
    table.write_text(
        markdown_table(outcome.runs) + "\n\n" + "\n".join(summary_lines(outcome)) + "\n",
        encoding="utf-8",
    )
    matrix = out_dir / "scenarios_ttc.md"
    matrix.write_text(ttc_matrix(outcome.runs) + "\n", encoding="utf-8")
    paths = {
        "json": write_json_atomic(out_dir / "scenarios.json", data),
        "table": table,
        "matrix": matrix,
    }
    noise = noise_cost_table(outcome.runs)
    if noise is not None:
        paths["noise"] = out_dir / "scenarios_noise.md"
        paths["noise"].write_text(noise + "\n", encoding="utf-8")
    return paths
