"""The work that fans out, as executor tasks: DP tables, ADP networks, RL models, evaluations.

Each ``*_tasks`` function lists the tasks whose artefact the artifacts folder does not hold
yet, keyed by the artefact's stem (its inputs hash); each task's function runs on a worker
in a temporary folder laid out like the artifacts folder (``dp/``, ``adp/``, ``rl/``) and
receives the files it needs as bytes (a DP teacher's table, a model to evaluate), so the
worker needs the toolkit installed and nothing else. :mod:`.executor` sends back what the
task wrote, and the driver writes it into its own folders. The order of the phases (tables,
then the networks trained from them, then the evaluations that use both) keeps two tasks
from solving the same table.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import RL_TABLE_TEACHERS, Config
from .cycles import DriveCycle, load_cycle
from .dp.table import (
    inputs_hash,
    save_value_table,
    solve_value_table,
    table_stem,
    training_chain,
    training_cycles,
)
from .executor import LOCAL, ExecutorOptions, Outcome, Task, run_tasks, session
from .model import Models, build_models
from .policies import REGISTRY, Evaluation, PolicyKind, evaluate
from .resources import shipped_adp_models_dir, shipped_rl_models_dir

DP, ADP, RL = "dp", "adp", "rl"


def folders(artifacts: str | Path) -> dict[str, Path]:
    """Where the driver writes each kind of file: ``artifacts/dp``, ``/adp``, ``/rl``."""
    root = Path(artifacts)
    return {DP: root / DP, ADP: root / ADP, RL: root / RL}


def _files(folder: Path, sub: str, stem: str, suffixes: Sequence[str]) -> dict[str, bytes]:
    """The driver's files ``folder/stem+suffix`` as task inputs under ``sub/``."""
    found = {}
    for suffix in suffixes:
        path = folder / f"{stem}{suffix}"
        if path.is_file():
            found[f"{sub}/{path.name}"] = path.read_bytes()
    return found


# --- DP tables -----------------------------------------------------------------------


def solve_table_task(folder: Path, config: Config, cycles: tuple[str, ...], sub: str) -> dict:
    """Worker: solve the table of ``cycles`` and save it in ``folder/sub``."""
    table = solve_value_table(config, build_models(config), cycles, progress=False)
    save_value_table(table, folder / sub)
    return table.metadata


def table_key(config: Config, models: Models, cycles: Sequence[str]) -> str:
    """The table's file stem (its training cycles and inputs hash)."""
    chain = training_chain(config, cycles)
    return table_stem(chain.cycles, inputs_hash(config, models, chain))


def table_tasks(
    requests: Sequence[tuple[Config, tuple[str, ...]]],
    folder: str | Path,
    sub: str = DP,
) -> list[Task]:
    """A solve task for each distinct (config, training cycles) table ``folder`` lacks."""
    tasks: dict[str, Task] = {}
    for config, cycles in requests:
        stem = table_key(config, build_models(config), cycles)
        if stem not in tasks and not (Path(folder) / f"{stem}.npz").is_file():
            tasks[stem] = Task(
                stem, f"DP {'+'.join(cycles)}", solve_table_task, (config, cycles, sub)
            )
    return list(tasks.values())


def table_inputs(
    config: Config, models: Models, cycles: Sequence[str], folder: Path
) -> dict[str, bytes]:
    return _files(folder, DP, table_key(config, models, cycles), (".npz", ".json"))


# --- ADP value networks --------------------------------------------------------------


def adp_train_task(folder: Path, config: Config, cycles: tuple[str, ...]) -> dict[str, Any]:
    """Worker: the network's table (from the inputs, else solved) and the network."""
    # deferred: torch, onnxruntime (adp), so that a DP task's worker does not load them
    from .adp.artifact import adp_value_table, train_adp_model

    models = build_models(config)
    table = adp_value_table(config, models, cycles, folder / DP, progress=False)
    _, summary = train_adp_model(table, config, folder / ADP, progress=False)
    return summary


def adp_tasks(
    config: Config,
    sets: Sequence[tuple[str, ...]],
    where: Mapping[str, Path],
) -> list[Task]:
    """A training task for each training set whose value network is neither shipped nor in
    ``where["adp"]``; its tables in ``where["dp"]`` travel with it."""
    # deferred: torch, onnxruntime (adp), loaded only where networks are listed
    from .adp.artifact import adp_table_config, adp_table_key
    from .adp.artifact import model_stem as adp_model_stem

    tasks = []
    for cycles in sets:
        m = build_models(config)
        stem = adp_model_stem(adp_table_key(config, m, cycles), config)
        if any((d / f"{stem}.onnx").is_file() for d in (shipped_adp_models_dir(), where[ADP])):
            continue
        inputs = table_inputs(config, m, cycles, where[DP])
        inputs |= table_inputs(adp_table_config(config), m, cycles, where[DP])
        tasks.append(
            Task(stem, f"ADP {'+'.join(cycles)}", adp_train_task, (config, cycles), inputs)
        )
    return tasks


# --- RL models -----------------------------------------------------------------------


def rl_train_task(
    folder: Path, algo: str, config: Config, cycles: tuple[str, ...]
) -> dict[str, Any]:
    """Worker: train, export and validate the model; its teacher's tables come as inputs."""
    # deferred: torch, SB3 (rl), so that a DP task's worker does not load them
    from .rl.artifact import train_rl_model

    _, summary = train_rl_model(
        algo, config, cycles, folder / RL, progress=False, tables_dir=folder / DP
    )
    return summary


def rl_config(config: Config, episodes: int | None) -> Config:
    """The config a model is trained with (``episodes`` overriding ``[rl] episodes``)."""
    if episodes is None or episodes == config.rl.episodes:
        return config
    return config.replace(rl=dataclasses.replace(config.rl, episodes=episodes))


def teacher_tables(config: Config, cycles: tuple[str, ...]) -> list[tuple[Config, tuple[str, ...]]]:
    """The DP tables a model's teacher is built on (none for IDM or without a teacher)."""
    # deferred: torch, SB3 (rl), loaded only where models are listed
    from .rl.demonstrations import teacher_chain_candidates

    if config.rl.teacher not in RL_TABLE_TEACHERS:
        return []
    return [(config, chain) for chain in teacher_chain_candidates(config, cycles)]


def rl_tasks(
    jobs: Sequence[tuple[str, Config, tuple[str, ...]]],
    where: Mapping[str, Path],
) -> list[Task]:
    """A training task for each (algorithm, config, training set) whose model is neither
    shipped nor in ``where["rl"]``; its teacher's tables in ``where["dp"]`` travel with it."""
    # deferred: torch, SB3 (rl), loaded only where models are listed
    from .rl.artifact import model_stem as rl_model_stem

    tasks: dict[str, Task] = {}
    for algo, config, cycles in jobs:
        stem = rl_model_stem(algo, cycles, config)
        if stem in tasks or any(
            (d / f"{stem}.onnx").is_file() for d in (shipped_rl_models_dir(), where[RL])
        ):
            continue
        inputs: dict[str, bytes] = {}
        for table_config, chain in teacher_tables(config, cycles):
            inputs |= table_inputs(table_config, build_models(table_config), chain, where[DP])
        label = f"{algo} {'+'.join(cycles)} seed {config.rl.seed}"
        tasks[stem] = Task(stem, label, rl_train_task, (algo, config, cycles), inputs)
    return list(tasks.values())


Phase = Callable[[], Sequence[Task]]


def run_phases(
    phases: Sequence[Phase],
    dest: Mapping[str, Path] | Path,
    options: ExecutorOptions,
    progress: bool,
    desc: str,
) -> Outcome:
    """Each phase's tasks, listed once the previous phase's files are written (a task's
    inputs are read then); one outcome."""
    total = Outcome()
    with session(options):  # one Ray for all the phases
        for n, phase in enumerate(phases):
            tasks = phase()
            outcome = run_tasks(tasks, dest, options, progress, f"{desc} {n + 1}/{len(phases)}")
            total.outputs.update(outcome.outputs)
            total.failed.update(outcome.failed)
            total.written.extend(outcome.written)
    return total


# --- learned artefacts of the registry -----------------------------------------------


@dataclass
class Needs:
    """What a set of evaluations needs made: DP tables, ADP and RL networks."""

    tables: list[tuple[Config, tuple[str, ...]]] = field(default_factory=list)
    adp: list[tuple[Config, tuple[str, ...]]] = field(default_factory=list)
    rl: list[tuple[str, Config, tuple[str, ...]]] = field(default_factory=list)

    def add_artefacts(
        self, config: Config, policies: Sequence[str], cycles: Sequence[str], artifacts: Path
    ) -> None:
        """The missing artefacts of ``policies`` for ``cycles`` and the tables they need."""
        models = build_models(config)
        for name in policies:
            spec = REGISTRY[name]
            if spec.artefact is None:
                continue
            for train in spec.artefact.training_sets(config, cycles):
                if spec.artefact.find(config, models, train, Path(artifacts)) is not None:
                    continue
                if spec.kind is PolicyKind.VALUE_NETWORK:
                    self.adp.append((config, train))
                    self.tables.append((config, train))
                else:
                    self.rl.append((name, config, train))
                    self.tables.extend(teacher_tables(config, train))

    def phases(self, where: Mapping[str, Path]) -> list[Phase]:
        """The tables, then the networks (whose tables travel with them)."""

        def networks() -> list[Task]:
            tasks = [t for c, s in self.adp for t in adp_tasks(c, [s], where)]
            return tasks + rl_tasks(self.rl, where)

        return [lambda: table_tasks(self.tables, where[DP]), networks]


# --- evaluations ---------------------------------------------------------------------


@dataclass(frozen=True)
class EvalJob:
    """One (cycle, protocol) of an evaluation: every policy against the same front run (the
    cycle travels as data: a CSV file need not be on the worker)."""

    key: str
    config: Config
    policies: tuple[str, ...]
    cycle: DriveCycle
    protocol: str
    with_oracle: bool = True


def evaluate_task(folder: Path, job: EvalJob) -> Evaluation:
    """Worker: :func:`.policies.evaluate` on one cycle and protocol, artefacts from the inputs."""
    return evaluate(
        list(job.policies),
        [job.cycle],
        [job.protocol],
        job.config,
        progress=False,
        artifacts_dir=folder,
        with_oracle=job.with_oracle,
    )


def _evaluation_inputs(job: EvalJob, artifacts: Path) -> dict[str, bytes]:
    """The driver's artefacts the job's policies read (the shipped ones are on the worker)."""
    # deferred: torch, onnxruntime, SB3 (adp, rl), loaded only where networks are listed
    from .adp.artifact import adp_table_key
    from .adp.artifact import model_stem as adp_model_stem
    from .rl.artifact import model_stem as rl_model_stem

    where, config, m = folders(artifacts), job.config, build_models(job.config)
    inputs: dict[str, bytes] = {}
    for name in job.policies:
        spec = REGISTRY[name]
        if spec.kind is PolicyKind.TABLE_LOOKAHEAD:
            inputs |= table_inputs(config, m, training_cycles(config, job.cycle.name), where[DP])
        elif spec.kind is PolicyKind.VALUE_NETWORK:
            train = training_cycles(config, job.cycle.name)
            stem = adp_model_stem(adp_table_key(config, m, train), config)
            inputs |= _files(where[ADP], ADP, stem, (".onnx", ".json"))
        elif spec.kind is PolicyKind.POLICY_NETWORK:
            train = spec.artefact.training_sets(config, [job.cycle.name])[0]
            inputs |= _files(where[RL], RL, rl_model_stem(name, train, config), (".onnx", ".json"))
    return inputs


def evaluation_needs(jobs: Sequence[EvalJob], artifacts: str | Path) -> Needs:
    """The jobs' missing artefacts: DP-Forward's tables, ADP's and RL's networks."""
    needs = Needs()
    by_config: dict[str, tuple[Config, set[str], list[str]]] = {}
    for job in jobs:
        entry = by_config.setdefault(repr(job.config), (job.config, set(), []))
        entry[1].update(job.policies)
        entry[2].append(job.cycle.name)
        if any(REGISTRY[p].kind is PolicyKind.TABLE_LOOKAHEAD for p in job.policies):
            needs.tables.append((job.config, training_cycles(job.config, job.cycle.name)))
    for config, policies, cycles in by_config.values():
        needs.add_artefacts(config, sorted(policies), sorted(set(cycles)), Path(artifacts))
    return needs


def evaluate_jobs(
    jobs: Sequence[EvalJob],
    artifacts: str | Path,
    options: ExecutorOptions = LOCAL,
    progress: bool = True,
) -> tuple[dict[str, Evaluation], Outcome]:
    """Every job's evaluation by its key (in the jobs' order; a failed job's is left out)
    and the outcome of all the tasks (the failures of the artefacts' and the jobs' tasks)."""
    dest = folders(artifacts)

    def evaluations() -> list[Task]:  # listed once the artefacts are written: they travel
        return [
            Task(
                job.key,
                f"evaluate {job.cycle.name} {job.protocol}",
                evaluate_task,
                (job,),
                _evaluation_inputs(job, Path(artifacts)),
            )
            for job in jobs
        ]

    phases = [*evaluation_needs(jobs, artifacts).phases(dest), evaluations]
    outcome = run_phases(phases, dest, options, progress, "evaluate")
    return {j.key: outcome.value(j.key) for j in jobs if j.key in outcome.outputs}, outcome


def evaluate_sweep(
    policies: Sequence[str],
    cycles: Sequence[str],
    protocols: Sequence[str],
    config: Config,
    artifacts: str | Path,
    options: ExecutorOptions = LOCAL,
    progress: bool = True,
    with_oracle: bool = True,
) -> Evaluation:
    """:func:`.policies.evaluate` as one task per (cycle, protocol): the same rows in the
    same order; raises on a failed task (after the others have finished)."""
    jobs = [
        EvalJob(f"{cycle.name}:{protocol}", config, tuple(policies), cycle, protocol, with_oracle)
        for cycle in (load_cycle(c) for c in cycles)
        for protocol in protocols
    ]
    evaluations, outcome = evaluate_jobs(jobs, artifacts, options, progress)
    outcome.raise_failures()
    return merge(list(evaluations.values()))


def merge(evaluations: Sequence[Evaluation]) -> Evaluation:
    runs, rows, notes = [], [], []
    for e in evaluations:
        runs += e.runs
        rows += e.rows
        notes += [n for n in e.notes if n not in notes]
    return Evaluation(runs, rows, notes)
