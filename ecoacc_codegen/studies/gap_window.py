"""The gap-window study: what a longer sensor range is worth.

The DP controllers save energy by letting the gap grow (the paper allows 2000 m); a radar
sees 150-250 m. For each largest gap (``[constraints] gap_max_m``) the study solves (or
finds) the DP table of that window and drives ``front``, ``idm``, ``dp1``, ``dp2`` and the
``oracle`` (the bound of the same window) on the cycles under one protocol: the ratio of
km/kWh to the front vehicle and the oracle share, per window.

The grids follow the window (:func:`grid_step_m`): the DP's gap step is
``gap_max / DP_GAP_CELLS`` and the oracle's ``gap_max / ORACLE_GAP_CELLS``, at least
``MIN_GAP_STEP_M`` and at most the base config's step. The DP tables are solved with
:data:`FAST_DP` (the accelerated solver) unless the caller keeps the config's solver.
The learned controllers (ADP, DQN, DDPG) join with ``StudyOptions.learned``: each window
needs its own trained model (the shipped ones serve only the window whose table they were
trained on), so the missing ones are trained first, with the base config's ``[adp]`` and
``[rl]`` settings, as executor tasks (their tables, then the networks).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import Config, config_to_toml
from ..cycles import load_cycle
from ..dp.table import training_cycles
from ..errors import ConfigError
from ..executor import LOCAL, ExecutorOptions
from ..fileio import write_json_atomic, write_text_atomic
from ..model import build_models
from ..policies import PolicyKind, names_of
from ..provenance import digest, toolkit_hash
from ..sweep import EvalJob, Needs, evaluate_jobs, folders, run_phases, table_key
from .common import CONTROLLERS, STUDY_POLICIES, read_cached, study_rows, with_overrides
from .figures import gap_window_figure

#: The study's windows [m]: radar ranges (150-250 m), then up to the paper's 2000 m.
DEFAULT_GAPS_M = (50.0, 100.0, 150.0, 200.0, 300.0, 500.0, 1000.0, 2000.0)
#: Gap cells of a window's DP table and of its oracle (the grid step follows the window).
DP_GAP_CELLS = 60
ORACLE_GAP_CELLS = 100
MIN_GAP_STEP_M = 1.0
#: The DP solver of the study's tables (a table within the solver's tolerance, faster).
FAST_DP = {"solver": "accelerated", "evaluation_sweeps": 20}
#: The controllers that need a model trained per window (in the study on request).
LEARNED = (*names_of(PolicyKind.VALUE_NETWORK), *names_of(PolicyKind.POLICY_NETWORK))


def left_out_note(left_out: Sequence[str]) -> str:
    """The sentence naming the learned controllers a study left out (empty: none)."""
    if not left_out:
        return ""
    return (
        f"Not in this study: {', '.join(left_out)} (each window needs its own trained model; "
        "add them with --learned)."
    )


#: A typical automotive radar's range [m], shaded in the figure.
RADAR_RANGE_M = (150.0, 250.0)


def grid_step_m(gap_max_m: float, cells: int, largest_step_m: float) -> float:
    """``gap_max_m / cells``, at least :data:`MIN_GAP_STEP_M`, at most ``largest_step_m``."""
    return min(largest_step_m, max(MIN_GAP_STEP_M, gap_max_m / cells))


def window_config(base: Config, gap_max_m: float, fast_dp: bool = True) -> Config:
    """``base`` with the largest gap ``gap_max_m`` and the DP and oracle grids scaled to it."""
    dp: dict[str, Any] = {"gap_step_m": grid_step_m(gap_max_m, DP_GAP_CELLS, base.dp.gap_step_m)}
    if fast_dp:
        dp |= FAST_DP
    oracle_step_m = grid_step_m(gap_max_m, ORACLE_GAP_CELLS, base.oracle.gap_step_m)
    overrides = {
        "constraints": {"gap_max_m": float(gap_max_m)},
        "dp": dp,
        "oracle": {"gap_step_m": oracle_step_m},
    }
    return with_overrides(base, overrides, f"{base.source}, gap window {gap_max_m:g} m")


def smallest_window_m(base: Config) -> float:
    """The smallest largest gap a run can start in: the initial gap ``d(0)``."""
    return base.simulation.initial_gap_m


def check_gaps(gaps_m: Sequence[float], base: Config) -> list[float]:
    """The windows sorted and unique; a ConfigError on none, or on one below the initial gap."""
    if not gaps_m:
        raise ConfigError("--gaps: name at least one largest gap [m]")
    floor_m = smallest_window_m(base)
    for gap in gaps_m:
        if not gap >= floor_m:  # also NaN
            raise ConfigError(
                f"--gaps: {gap:g} m is below the initial gap {floor_m:g} m "
                "([simulation] initial_gap_m): a run would start outside its window"
            )
        if gap <= base.constraints.standstill_gap_m:
            raise ConfigError(
                f"--gaps: {gap:g} m is not above the standstill gap "
                f"{base.constraints.standstill_gap_m:g} m ([constraints] standstill_gap_m)"
            )
    return sorted(set(float(g) for g in gaps_m))


def parse_gaps(text: str) -> list[float]:
    """``"50,100"`` -> ``[50.0, 100.0]``; a ConfigError names what is not a number."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            out.append(float(part))
        except ValueError:
            raise ConfigError(f"--gaps: '{part}' is not a gap in metres") from None
    return out


@dataclass
class WindowResult:
    """One window's grids and one row per (policy, cycle)."""

    gap_max_m: float
    dp_gap_step_m: float
    oracle_gap_step_m: float
    dp_solver: str
    dp_feasible_share: float | None  # of the DP table's states
    rows: list[dict[str, Any]] = field(default_factory=list)

    def row(self, policy: str, cycle: str) -> dict[str, Any]:
        return next(r for r in self.rows if r["policy"] == policy and r["cycle"] == cycle)


@dataclass(frozen=True)
class StudyOptions:
    """The study's cycles, protocol and solver choice, and where its tasks run."""

    cycles: tuple[str, ...]
    protocol: str = "trip"
    fast_dp: bool = True
    executor: ExecutorOptions = LOCAL
    learned: tuple[str, ...] = ()  # of LEARNED: trained per window where missing

    @property
    def policies(self) -> tuple[str, ...]:
        """The study's policies, the learned ones before the oracle."""
        bound = "oracle"
        return (*(p for p in STUDY_POLICIES if p != bound), *self.learned, bound)

    @property
    def left_out(self) -> tuple[str, ...]:
        return tuple(name for name in LEARNED if name not in self.learned)


def check_learned(names: Sequence[str]) -> tuple[str, ...]:
    """The learned controllers in the registry's order; a ConfigError names an unknown one."""
    for name in names:
        if name not in LEARNED:
            raise ConfigError(
                f"--learned: '{name}' is not a learned controller ({', '.join(LEARNED)})"
            )
    return tuple(name for name in LEARNED if name in names)


def window_key(config: Config, options: StudyOptions) -> str:
    """What a window's result depends on: its config, the cycles, the protocol, the learned
    controllers, the toolkit."""
    parts = [config_to_toml(config), list(options.cycles), options.protocol, toolkit_hash()]
    if options.learned:
        parts.append(list(options.learned))
    return digest(*parts)


def run_window(
    config: Config, options: StudyOptions, artifacts_dir: Path, progress: bool = True
) -> WindowResult:
    """The window's missing learned models trained, its DP table found or solved, then every
    policy on every cycle: tasks."""
    if options.learned:
        train_missing(config, options, artifacts_dir, progress)
    jobs = [
        EvalJob(f"{cycle}", config, options.policies, load_cycle(cycle), options.protocol)
        for cycle in options.cycles
    ]
    evaluations, outcome = evaluate_jobs(jobs, artifacts_dir, options.executor, progress)
    outcome.raise_failures()
    rows = [row for job in jobs for row in evaluations[job.key].rows]
    return WindowResult(
        gap_max_m=config.constraints.gap_max_m,
        dp_gap_step_m=config.dp.gap_step_m,
        oracle_gap_step_m=config.oracle.gap_step_m,
        dp_solver=f"{config.dp.solver}, evaluation_sweeps = {config.dp.evaluation_sweeps}",
        dp_feasible_share=feasible_share(config, artifacts_dir),
        rows=study_rows(rows),
    )


def train_missing(
    config: Config, options: StudyOptions, artifacts_dir: Path, progress: bool
) -> None:
    """The window's learned models that ``artifacts_dir`` (or the shipped ones) lack, trained
    now with the config's settings: their DP tables, then the networks."""
    needs = Needs()
    needs.add_artefacts(config, options.learned, options.cycles, artifacts_dir)
    if not (needs.adp or needs.rl):
        return
    where = folders(artifacts_dir)
    label = f"training for the {config.constraints.gap_max_m:g} m window"
    run_phases(needs.phases(where), where, options.executor, progress, label).raise_failures()


def feasible_share(config: Config, artifacts_dir: Path) -> float | None:
    """The share of the window's DP table states that are feasible (None: no table file)."""
    stem = table_key(config, build_models(config), training_cycles(config))
    path = folders(artifacts_dir)["dp"] / f"{stem}.json"
    if not path.is_file():
        return None
    meta = json.loads(path.read_text(encoding="utf-8"))
    return meta["feasible_states"] / meta["states"]


def run_study(
    base: Config,
    gaps_m: Sequence[float],
    options: StudyOptions,
    out_dir: Path,
    artifacts_dir: Path,
    progress: bool = True,
    on_window: Callable[[WindowResult, bool], None] | None = None,
) -> list[WindowResult]:
    """Every window in turn (``on_window(result, reused)`` after each); a window whose
    inputs did not change is read back from ``out_dir/window-<gap>m.json``."""
    results = []
    for gap in check_gaps(gaps_m, base):
        config = window_config(base, gap, options.fast_dp)
        path = out_dir / f"window-{gap:g}m.json"
        key = window_key(config, options)
        cached = read_cached(path, key)
        if cached is None:
            result = run_window(config, options, artifacts_dir, progress)
            write_json_atomic(path, {"key": key, **result.__dict__})
        else:
            result = WindowResult(**cached)
        results.append(result)
        if on_window is not None:
            on_window(result, cached is not None)
    return results


def ratio_text(row: dict[str, Any]) -> str:
    """The ratio as ``112.0``; a run that did not complete its trip says so."""
    ratio = row["ratio_vs_front_pct"]
    if row.get("trip_completed") is False:
        return "trip not completed" + (f" ({ratio:.1f})" if ratio is not None else "")
    return "-" if ratio is None else f"{ratio:.1f}"


def summary_line(result: WindowResult) -> str:
    """``gap window 2000 m: dp2 hwfet 112.0 / ...``: the window's DP-II and oracle ratios."""
    cycles = list(dict.fromkeys(r["cycle"] for r in result.rows))
    parts = []
    for policy in ("dp2", "oracle"):
        cells = [f"{c} {ratio_text(result.row(policy, c))}" for c in cycles]
        parts.append(f"{policy} " + " / ".join(cells))
    share = result.dp_feasible_share
    feasible = f"; DP table feasible at {100 * share:.1f} % of its states" if share else ""
    return f"gap window {result.gap_max_m:g} m: " + "; ".join(parts) + f" [% of front]{feasible}"


def cycles_of(results: Sequence[WindowResult]) -> list[str]:
    return list(dict.fromkeys(r["cycle"] for r in results[0].rows)) if results else []


def policies_of(results: Sequence[WindowResult]) -> list[str]:
    """The followers in the results, in the study's order (IDM, DP, learned, oracle)."""
    seen = {r["policy"] for result in results for r in result.rows}
    order = ("idm", *CONTROLLERS, *LEARNED, "oracle")
    return [name for name in order if name in seen]


def markdown_table(results: Sequence[WindowResult]) -> str:
    """Ratio % (oracle share) per window, policy and cycle, and the largest gap used."""
    cycles = cycles_of(results)
    head = ["largest gap [m]", "DP / oracle gap step [m]", "policy", *cycles]
    head += ["largest gap driven [m]"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * len(head)) + " |"]
    for result in results:
        steps = f"{result.dp_gap_step_m:.3g} / {result.oracle_gap_step_m:.3g}"
        for policy in policies_of(results):
            cells = []
            for cycle in cycles:
                row = result.row(policy, cycle)
                share = row["oracle_gain_share"]
                cells.append(
                    ratio_text(row)
                    + (f" ({share:.2f})" if share is not None and policy != "oracle" else "")
                )
            used = max(result.row(policy, c)["max_gap_m"] or 0.0 for c in cycles)
            lines.append(
                f"| {result.gap_max_m:g} | {steps} | {policy} | "
                + " | ".join(cells)
                + f" | {used:.0f} |"
            )
    return "\n".join(lines)


def write_study(
    results: Sequence[WindowResult], options: StudyOptions, config_source: str, out_dir: Path
) -> dict[str, Path]:
    """``gap_window.md``, ``gap_window.json`` and ``gap_window.png`` in ``out_dir``."""
    text = "\n\n".join(
        [
            f"# Gap window: ratio to the front vehicle [%] (oracle share), "
            f"{options.protocol} protocol",
            f"Config: {config_source}. DP gap step: largest gap / {DP_GAP_CELLS} and oracle gap "
            f"step: largest gap / {ORACLE_GAP_CELLS}, each at least {MIN_GAP_STEP_M:g} m and at "
            f"most the config's; DP solver: {results[0].dp_solver if results else '-'}.",
            *filter(None, [left_out_note(options.left_out)]),
            markdown_table(results),
            "![ratio to the front vehicle against the largest gap](gap_window.png)",
        ]
    )
    data = {
        "config_source": config_source,
        "protocol": options.protocol,
        "cycles": list(options.cycles),
        "policies": list(options.policies),
        "left_out": list(options.left_out),
        "grid_rule": {
            "dp_gap_cells": DP_GAP_CELLS,
            "oracle_gap_cells": ORACLE_GAP_CELLS,
            "min_gap_step_m": MIN_GAP_STEP_M,
        },
        "windows": [r.__dict__ for r in results],
    }
    return {
        "markdown": write_text_atomic(out_dir / "gap_window.md", text + "\n"),
        "json": write_json_atomic(out_dir / "gap_window.json", data),
        "figure": gap_window_figure(
            results,
            policies_of(results),
            options.protocol,
            RADAR_RANGE_M,
            out_dir / "gap_window.png",
        ),
    }
