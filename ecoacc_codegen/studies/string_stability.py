"""String stability: does a speed dip of the front vehicle grow along a column of hosts?

N hosts (every one the same controller, its own instance) follow a front vehicle that
cruises at a steady speed, dips and comes back (:class:`Dip`). Each column is driven
twice, with the dip and without it (the same start, the front vehicle at the cruise
speed throughout); a car's speed deviation is the difference between the two runs, so a
host that has not settled by the dip (one still falling back) is measured by what the
dip changed, not by its drift. For a settled column this is the deviation from the
cruise speed. For each car the peak deviation from the dip's start on is measured, and
the car-to-car gain ``|dv_i| / |dv_(i-1)|``; a column is string stable when every gain
is at most 1. The oracle is left out: it needs its front car's whole future, and in a
column that is the trajectory of the host ahead, which no one knows in advance.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import DriveCycle
from ..errors import ConfigError, EcoAccError
from ..fileio import write_json_atomic
from ..model import Models, build_models
from ..policies import PolicyContext, PolicyKind, check_policy_names, make_policy, names_of
from ..policies.registry import REGISTRY
from ..simulation.column import ColumnRun, simulate_column
from ..simulation.policy import MotorBrake, Observation, Policy
from ..verify.reference import ReferenceStep, StepInput
from .figures import string_stability_figure

_log = logging.getLogger(__name__)

#: The column's controllers: every deployable follower policy (the oracle is no follower
#: of a car whose future is unknown, the front vehicle is car 0 itself).
STUDY_POLICIES = names_of(
    PolicyKind.BASELINE,
    PolicyKind.TABLE_LOOKAHEAD,
    PolicyKind.VALUE_NETWORK,
    PolicyKind.POLICY_NETWORK,
)
DEFAULT_CARS = 5
#: Settle check: the hosts' largest speed deviation over this last stretch before the dip.
SETTLE_CHECK_S = 60.0
#: A gain this close above 1 is round-off of equal peaks (the DP controllers' speeds lie on
#: a grid, so two cars can dip by exactly as much), not growth.
ROUND_OFF = 1e-9


@dataclass(frozen=True)
class Dip:
    """The front vehicle's speed: ``speed_mps`` for ``settle_s``, a raised-cosine fall
    by ``dip_mps`` in ``down_s``, ``hold_s`` at the bottom, a raised-cosine rise back in
    ``up_s``, then ``recover_s`` at ``speed_mps`` again."""

    speed_mps: float = 20.0
    dip_mps: float = 10.0 / 3.6
    settle_s: float = 1800.0
    down_s: float = 10.0
    hold_s: float = 10.0
    up_s: float = 10.0
    recover_s: float = 180.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value >= 0.0):
                raise EcoAccError(f"dip: {name} must be a finite number >= 0, got {value!r}")
        if self.dip_mps <= 0.0 or self.dip_mps > self.speed_mps:
            raise EcoAccError(
                f"dip: the dip ({self.dip_mps:g} m/s) must be > 0 and at most the cruise "
                f"speed ({self.speed_mps:g} m/s)"
            )

    @property
    def start_s(self) -> float:
        """When the front vehicle starts to slow down."""
        return self.settle_s

    @property
    def duration_s(self) -> float:
        return self.settle_s + self.down_s + self.hold_s + self.up_s + self.recover_s

    def speed_at(self, t_s: np.ndarray) -> np.ndarray:
        """The front speed at the times ``t_s``."""
        t = np.asarray(t_s, dtype=float) - self.settle_s
        depth = np.zeros_like(t)
        falling = (t > 0.0) & (t < self.down_s)
        depth[falling] = _raised_cosine(t[falling] / self.down_s)
        rise_start = self.down_s + self.hold_s
        depth[(t >= self.down_s) & (t <= rise_start)] = 1.0
        rising = (t > rise_start) & (t < rise_start + self.up_s)
        depth[rising] = 1.0 - _raised_cosine((t[rising] - rise_start) / self.up_s)
        return self.speed_mps - self.dip_mps * depth

    def cycle(self, sample_s: float = 0.1, disturbed: bool = True) -> DriveCycle:
        """The front vehicle's trace, sampled every ``sample_s`` (``disturbed=False``: the
        cruise speed throughout, the same duration)."""
        t = np.arange(0.0, self.duration_s + 0.5 * sample_s, sample_s)
        if not disturbed:
            return DriveCycle("cruise", t, np.full_like(t, self.speed_mps), "no dip")
        return DriveCycle("dip", t, self.speed_at(t), "string-stability dip")


def _raised_cosine(x: np.ndarray) -> np.ndarray:
    """0 at x = 0 to 1 at x = 1 with zero slope at both ends."""
    return 0.5 * (1.0 - np.cos(math.pi * x))


# --- the measure -----------------------------------------------------------------


def peak_deviations_mps(
    time_s: np.ndarray,
    speed_mps: np.ndarray,
    reference_mps: float | np.ndarray,
    start_s: float,
) -> np.ndarray:
    """Per car (rows of ``speed_mps``), the largest |v - reference| from ``start_s`` on;
    ``reference_mps`` is one speed or the undisturbed speeds (same shape)."""
    window = np.asarray(time_s) >= start_s
    deviation = np.asarray(speed_mps) - np.broadcast_to(reference_mps, np.shape(speed_mps))
    return np.max(np.abs(deviation[:, window]), axis=1)


def string_gains(peaks_mps: Sequence[float]) -> np.ndarray:
    """Car-to-car gains ``peak_i / peak_(i-1)`` (one fewer than cars); after a 0 peak the
    gain is 0 if this car's peak is 0 too (nothing passed on), else inf."""
    p = np.asarray(peaks_mps, dtype=float)
    ahead, own = p[:-1], p[1:]
    safe = np.where(ahead > 0.0, ahead, 1.0)
    return np.where(ahead > 0.0, own / safe, np.where(own > 0.0, np.inf, 0.0))


def is_string_stable(gains: Sequence[float]) -> bool:
    """Every car-to-car gain is at most 1 (within :data:`ROUND_OFF`)."""
    return bool(np.all(np.asarray(gains) <= 1.0 + ROUND_OFF))


@dataclass
class ColumnResult:
    """One controller's column: the per-car figures and the speed traces."""

    policy: str
    #: "python"; "c": the exported step function through ctypes; "python-coded": the DP
    #: controller in Python on the table as the export codes it
    runner: str
    peaks_mps: list[float]  # car 0 (the front vehicle) first
    gains: list[float]  # car 1 / car 0 first
    overall_gain: float  # car N / car 0
    string_stable: bool
    min_speed_mps: list[float]  # from the dip's start on
    settle_deviation_mps: list[float]  # hosts: max |v - cruise| over the last minute before
    speed_at_dip_mps: list[float]  # hosts
    gap_at_dip_m: list[float]  # hosts
    min_gap_m: list[float]  # hosts, whole run
    min_gap_from_dip_m: list[float]  # hosts, from the dip's start on
    max_gap_m: list[float]  # hosts, whole run
    collisions: list[int]  # hosts: samples with gap <= 0
    energy_kWh: list[float]  # hosts, whole run
    time_s: list[float] = field(repr=False, default_factory=list)
    speed_mps: list[list[float]] = field(repr=False, default_factory=list)  # car 0 first


def column_result(
    run: ColumnRun, undisturbed: ColumnRun, dip: Dip, policy: str, runner: str
) -> ColumnResult:
    """The study's figures of one column run against the same column without the dip."""
    t = run.time_s
    peaks = peak_deviations_mps(t, run.speed_mps, undisturbed.speed_mps, dip.start_s)
    gains = string_gains(peaks)
    window = t >= dip.start_s
    before = (t >= dip.start_s - SETTLE_CHECK_S) & ~window
    at_dip = int(np.searchsorted(t, dip.start_s))
    return ColumnResult(
        policy=policy,
        runner=runner,
        peaks_mps=peaks.tolist(),
        gains=gains.tolist(),
        overall_gain=float(string_gains([peaks[0], peaks[-1]])[0]),
        string_stable=is_string_stable(gains),
        min_speed_mps=np.min(run.speed_mps[:, window], axis=1).tolist(),
        settle_deviation_mps=np.max(
            np.abs(run.speed_mps[1:, before] - dip.speed_mps), axis=1, initial=0.0
        ).tolist(),
        speed_at_dip_mps=run.speed_mps[1:, min(at_dip, t.size - 1)].tolist(),
        gap_at_dip_m=run.gap_m[:, min(at_dip, t.size - 1)].tolist(),
        min_gap_m=np.min(run.gap_m, axis=1).tolist(),
        min_gap_from_dip_m=np.min(run.gap_m[:, window], axis=1).tolist(),
        max_gap_m=np.max(run.gap_m, axis=1).tolist(),
        collisions=run.collision_samples().tolist(),
        energy_kWh=(run.plant_energy_J / 3.6e6).tolist(),
        time_s=t.tolist(),
        speed_mps=run.speed_mps.tolist(),
    )


# --- the study -------------------------------------------------------------------


@dataclass(frozen=True)
class StudySetup:
    """What the study drives: the dip, the column's length and the hosts' first gap."""

    dip: Dip = Dip()
    cars: int = DEFAULT_CARS
    initial_gap_m: float = 50.0

    def __post_init__(self) -> None:
        if self.cars < 1:
            raise EcoAccError(f"--cars must be at least 1, got {self.cars}")
        if not (math.isfinite(self.initial_gap_m) and self.initial_gap_m > 0.0):
            raise EcoAccError(f"initial gap must be > 0 m, got {self.initial_gap_m!r}")


def available_policies(
    names: Sequence[str], config: Config, models: Models, cycle: DriveCycle, artifacts: Path
) -> tuple[list[str], list[str]]:
    """The names whose artefacts exist (DP tables are solved on demand), and one line per
    learned policy left out for want of its model."""
    check_policy_names(list(names), STUDY_POLICIES)
    kept, notes = [], []
    for name in names:
        artefact = REGISTRY[name].artefact
        if artefact is not None:
            sets = artefact.training_sets(config, [cycle.name])
            missing = [s for s in sets if artefact.find(config, models, s, artifacts) is None]
            if missing:
                notes.append(
                    f"{name}: left out, no model for these settings "
                    f"(train one: {artefact.train_command})"
                )
                continue
        kept.append(name)
    return kept, notes


def python_hosts(
    name: str, cars: int, config: Config, models: Models, cycle: DriveCycle, artifacts: Path
) -> list[Policy]:
    """``cars`` instances of the named policy, built as ``ecoacc evaluate`` builds them."""
    context = PolicyContext(models, config, cycle, "paper", artifacts, progress=False)
    return [make_policy(name, context) for _ in range(cars)]


class _ReferencePolicy:
    """A :class:`~..verify.reference.ReferenceStep` (a Python policy behind the C step's
    input and output checks) as a simulator policy."""

    def __init__(self, name: str, reference) -> None:
        self.name, self.reference = name, reference

    def reset(self) -> None:
        self.reference.reset()

    def act(self, obs: Observation) -> MotorBrake:
        out = self.reference.step(StepInput(obs.gap_m, obs.speed_mps, obs.front_speed_mps))
        return MotorBrake(out.motor_force_N, out.brake_force_N)


def coded_table_hosts(
    name: str,
    cars: int,
    config: Config,
    models: Models,
    cycle: DriveCycle,
    artifacts: Path,
    generated: Path,
) -> list[Policy]:
    """``cars`` DP-Forward controllers (``dp1``, ``dp2``) reading their table as the export
    in ``generated`` codes it, behind the C step's input and output checks (the golden
    data's reference, :func:`..verify.golden.write_golden`)."""
    # deferred: numba (dp, and the export's table coding on it)
    from ..dp.expected import expected_value_table
    from ..dp.policies import FORWARD_POLICIES
    from ..dp.table import ensure_value_table, training_cycles
    from ..export.lut import DEFAULT_BARRIER_CELLS, build_table_export

    manifest = json.loads((Path(generated) / "manifest.json").read_text(encoding="utf-8"))
    train = training_cycles(config, cycle.name)
    table = ensure_value_table(config, models, train, artifacts / "dp", progress=False)
    info = manifest["value_table"]
    if info["source_hash"] != table.content_hash:
        raise EcoAccError(
            f"{generated}: its DP table {info['source_hash'][:12]} is not this config's "
            f"{table.content_hash[:12]}"
        )
    grid = tuple(manifest["table_grid"]) if manifest.get("table_grid") else None
    cells = tuple(info.get("barrier_cells", DEFAULT_BARRIER_CELLS))
    source = table if name == "dp2" else expected_value_table(table, config)
    export = build_table_export(source, manifest["table_dtype"], grid, cells)
    return [
        _ReferencePolicy(
            name,
            ReferenceStep(
                export.attach(FORWARD_POLICIES[name](table, models, config)),
                models,
                config,
                name == "dp2",
            ),
        )
        for _ in range(cars)
    ]


def exported_hosts(name: str, cars: int, generated: Path) -> list[Policy]:
    """``cars`` instances of the exported C step function (each its own state)."""
    # deferred: casadi, jinja2, cantools and numba behind the export's components
    from ..verify.cbinding import ExportedC
    from ..verify.fmu_check import CPolicy

    exported = ExportedC(generated)
    return [CPolicy(name, exported.step_function(name)) for _ in range(cars)]


def run_column(
    hosts: Sequence[Policy],
    setup: StudySetup,
    config: Config,
    models: Models,
    disturbed: bool = True,
) -> ColumnRun:
    """The column behind the dip (or behind the undisturbed cruise), every host starting
    at the cruise speed."""
    cycle = setup.dip.cycle(disturbed=disturbed)
    return simulate_column(hosts, cycle, models, config, setup.initial_gap_m, setup.dip.speed_mps)


def measure(
    hosts: Sequence[Policy], setup: StudySetup, config: Config, models: Models, runner: str
) -> ColumnResult:
    """The hosts' column with and without the dip, measured (the hosts are reset between)."""
    name = hosts[0].name
    undisturbed = run_column(hosts, setup, config, models, disturbed=False)
    run = run_column(hosts, setup, config, models)
    return column_result(run, undisturbed, setup.dip, name, runner)


def check_training_modes(config: Config) -> None:
    """The dip is no training cycle: a per-cycle training mode has nothing to train on."""
    for section, mode in (("dp", config.dp.training), ("rl", config.rl.training)):
        if mode == "per-cycle":
            raise ConfigError(
                f"[{section}] training = 'per-cycle' has no model for the synthetic dip; "
                "use 'all' or 'leave-one-out'"
            )


@dataclass
class StudyOutcome:
    """The study's rows (Python columns, then the exported C ones) and its notes."""

    setup: StudySetup
    results: list[ColumnResult]
    notes: list[str] = field(default_factory=list)
    agreement: list[dict[str, Any]] = field(default_factory=list)  # C against Python


def run_study(
    names: Sequence[str],
    setup: StudySetup,
    config: Config,
    artifacts: Path,
    exported: Path | None = None,
    on_result: Callable[[ColumnResult], None] | None = None,
) -> StudyOutcome:
    """Every named controller's column; with ``exported``, also the exported C columns of
    those that have a step function there, and how far they are from the Python ones."""
    check_training_modes(config)
    models = build_models(config)
    cycle = setup.dip.cycle()
    kept, notes = available_policies(names, config, models, cycle, artifacts)
    outcome = StudyOutcome(setup, [], notes)
    for note in notes:
        _log.warning("%s", note)
    for name in kept:
        _log.info("string stability: %s", name)
        hosts = python_hosts(name, setup.cars, config, models, cycle, artifacts)
        result = measure(hosts, setup, config, models, "python")
        outcome.results.append(result)
        if on_result is not None:
            on_result(result)
    if exported is not None:
        _run_exported(outcome, kept, setup, config, models, artifacts, exported, on_result)
    return outcome


def _run_exported(
    outcome: StudyOutcome,
    names: Sequence[str],
    setup: StudySetup,
    config: Config,
    models: Models,
    artifacts: Path,
    exported: Path,
    on_result: Callable[[ColumnResult], None] | None,
) -> None:
    # deferred: casadi, jinja2, cantools and numba behind the export's components
    from ..verify.cbinding import ExportedC

    in_c = set(ExportedC(exported).policies)
    for name in names:
        if name not in in_c:
            outcome.notes.append(f"{name}: no exported C step function in {exported}")
            continue
        python = next(r for r in outcome.results if r.policy == name)
        if name in names_of(PolicyKind.TABLE_LOOKAHEAD):
            hosts = coded_table_hosts(
                name, setup.cars, config, models, setup.dip.cycle(), artifacts, exported
            )
            python = measure(hosts, setup, config, models, "python-coded")
            outcome.results.append(python)
            if on_result is not None:
                on_result(python)
        result = measure(exported_hosts(name, setup.cars, exported), setup, config, models, "c")
        outcome.results.append(result)
        outcome.agreement.append(agreement(python, result))
        if on_result is not None:
            on_result(result)


def agreement(python: ColumnResult, c: ColumnResult) -> dict[str, Any]:
    """How far the exported C column is from the Python one (for DP-I and DP-II: the one
    on the table as exported)."""
    dv = np.abs(np.asarray(python.speed_mps) - np.asarray(c.speed_mps))
    return {
        "policy": python.policy,
        "against": python.runner,
        "max_speed_difference_mps": float(np.max(dv)),
        "max_gain_difference": float(np.max(np.abs(np.subtract(python.gains, c.gains)))),
        "same_verdict": python.string_stable == c.string_stable,
    }


# --- output ----------------------------------------------------------------------


def markdown_table(outcome: StudyOutcome) -> str:
    """Per controller: each car's peak deviation [km/h], the gains, overall gain, verdict."""
    cars = outcome.setup.cars
    head = ["controller", *(f"car {i}" for i in range(cars + 1))]
    head += [*(f"{i}/{i - 1}" for i in range(1, cars + 1)), f"{cars}/0", "stable"]
    head += ["settled [km/h]", "gaps at dip [m]", "min gap after [m]"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * len(head)) + " |"]
    for r in outcome.results:
        label = {"python": r.policy, "c": f"{r.policy} (C)"}.get(
            r.runner, f"{r.policy} (exported table)"
        )
        cells = [f"{3.6 * p:.2f}" for p in r.peaks_mps]
        cells += [f"{g:.3f}" for g in r.gains]
        cells += [f"{r.overall_gain:.3f}", "yes" if r.string_stable else "no"]
        cells.append(f"{3.6 * max(r.settle_deviation_mps):.2f}")
        cells.append(f"{min(r.gap_at_dip_m):.0f}-{max(r.gap_at_dip_m):.0f}")
        cells.append(f"{min(r.min_gap_from_dip_m):.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def describe(outcome: StudyOutcome) -> str:
    """The set-up in one line."""
    s = outcome.setup
    d = s.dip
    return (
        f"{s.cars} hosts behind a front vehicle at {d.speed_mps:g} m/s ({3.6 * d.speed_mps:.0f} "
        f"km/h), first gaps {s.initial_gap_m:g} m; settle {d.settle_s:g} s, dip of "
        f"{3.6 * d.dip_mps:.1f} km/h (raised cosine: {d.down_s:g} s down, {d.hold_s:g} s "
        f"held, {d.up_s:g} s up), {d.recover_s:g} s after. Car i: peak |dv| [km/h] from the "
        "dip on against the same column without the dip; i/i-1: the gains; settled: the "
        "hosts' largest |v - cruise| [km/h] over the minute before the dip; min gap after: "
        "the smallest gap from the dip on"
    )


_AGAINST = {"python": "Python", "python-coded": "Python on the exported table"}


def summary(outcome: StudyOutcome) -> str:
    """The set-up, the table, the notes and the C agreement as Markdown."""
    notes = "\n".join(f"- {n}" for n in outcome.notes)
    agree = "\n".join(
        f"- {a['policy']}: exported C against {_AGAINST[a['against']]}, largest speed difference "
        f"{a['max_speed_difference_mps']:.2e} m/s, largest gain difference "
        f"{a['max_gain_difference']:.2e}"
        for a in outcome.agreement
    )
    parts = (describe(outcome), markdown_table(outcome), notes, agree)
    return "\n\n".join(part for part in parts if part)


def write_study(outcome: StudyOutcome, out_dir: Path) -> dict[str, Path]:
    """``string_stability.json`` (the figures and each car's speed trace) and
    ``string_stability.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    data = {
        "setup": {"cars": outcome.setup.cars, "initial_gap_m": outcome.setup.initial_gap_m}
        | {"dip": asdict(outcome.setup.dip)},
        "results": [asdict(r) for r in outcome.results],
        "agreement": outcome.agreement,
        "notes": outcome.notes,
    }
    return {
        "json": write_json_atomic(out_dir / "string_stability.json", data),
        "figure": string_stability_figure(outcome, out_dir / "string_stability.png"),
    }
