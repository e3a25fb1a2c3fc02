"""The main job as stages, each skipped when its inputs have not changed since the last run.

Stages: fit the controller model, solve (or reuse) the DP table, find the learned artefacts,
evaluate every policy on every cycle under both protocols, export the C, build it, measure its
footprint while it runs over the bus (HiL), write the report. A stage's *key* is a hash of what it
depends on: the effective config, the toolkit's own sources (code, templates, package data) and
the artefacts it reads; ``pipeline.json`` in the results folder remembers the keys, so a second
run with nothing changed redoes only the report.
"""

from __future__ import annotations

import json
import logging
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import __version__
from .config import Config, config_to_toml
from .dp.table import ensure_value_table, training_cycles, value_table_path
from .errors import EcoAccError
from .executor import LOCAL, ExecutorOptions
from .export.components import step_policies
from .export.exporter import ExportRequest
from .export.fmu import build_fmus
from .export.folder import DEFAULT_EXPORT_FOLDER, check_export_folder, default_export_folder
from .fileio import write_atomic, write_json_atomic, write_text_atomic
from .hil.batch import HilBatch, hil_unavailable, result_name, run_hil_batch
from .model import build_models
from .policies import REGISTRY, exported_names, learned_names, policy_names
from .provenance import digest, file_sha256, toolkit_hash
from .report import STATE_FILE, write_report
from .report.document import SCENARIOS_DIR
from .scenarios.spec import shipped_scenarios
from .simulation.simulator import EvalProtocol
from .sweep import Needs, evaluate_sweep, folders, run_phases
from .tables import EVALUATION_COLUMNS, text_table
from .verify.checks import export_checked
from .verify.fmu_check import fmu_closed_loop
from .verify.footprint import footprint_inputs, footprint_report, format_footprint

_log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .model import Models

TRAJECTORY_KEYS = ("time_s", "speed_mps", "distance_m", "gap_m", "front_speed_mps")


@dataclass
class PipelineOptions:
    out: Path
    cycles: Sequence[str]
    artifacts: Path
    #: where the C goes (None: generated/ for the defaults, out/generated for another config)
    generated: Path | None = None
    train: bool = False  # train learned artefacts that are missing (else: skip those policies)
    hil: bool = True
    footprint: bool = True
    force: bool = False  # ignore the stage keys: redo everything; replace another config's C
    executor: ExecutorOptions = LOCAL  # where training and evaluation tasks run


@dataclass
class Stages:
    """``pipeline.json``: the stage keys of the last run and what the report needs to know."""

    path: Path
    data: dict[str, Any] = field(default_factory=dict)
    force: bool = False
    _lock: threading.RLock = field(default_factory=threading.RLock)  # stages run side by side

    @classmethod
    def load(cls, out: Path, force: bool) -> Stages:
        path = out / STATE_FILE
        data = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
        return cls(path, data, force)

    def run(self, name: str, key: str, outputs: Sequence[Path], work: Callable[[], Any]) -> bool:
        """Run ``work`` unless the stage's key and outputs are as left by the last run."""
        previous = self.data.get("stages", {}).get(name, {})
        if not self.force and previous.get("key") == key and all(p.exists() for p in outputs):
            _log.info(f"      unchanged since the last run (key {key[:12]}): reused")
            return False
        started = time.monotonic()
        result = work()
        stage = {"key": key, "seconds": round(time.monotonic() - started, 1)}
        if isinstance(result, dict):
            stage.update(result)
        self.record(name, stage)
        return True

    def record(self, name: str, stage: dict[str, Any]) -> None:
        with self._lock:
            self.data.setdefault("stages", {})[name] = stage
            self.save()

    def info(self, name: str) -> dict[str, Any]:
        return self.data.get("stages", {}).get(name, {})

    def save(self) -> None:
        with self._lock:
            write_json_atomic(self.path, self.data)


def run_pipeline(config: Config, options: PipelineOptions) -> int:
    """The main job; the report is ``options.out / report.md``."""
    options = replace(options, generated=export_folder(config, options))
    check_export_folder(options.generated, config, options.force)  # before minutes of work
    out = options.out
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages.load(out, options.force)
    toolkit = toolkit_hash()
    base = digest(toolkit, config_to_toml(config))
    total = 10
    step = _Progress(total)

    step("fitting the controller model to the motor map")
    models = build_models(config)
    write_text_atomic(out / "motor_fit.json", models.controller.fit.to_json())
    write_text_atomic(out / "config.toml", config_to_toml(config))

    step("DP-Backward value table (reused when its inputs hash matches)")
    table = ensure_value_table(config, models, training_cycles(config), options.artifacts / "dp")
    table_path = value_table_path(table, options.artifacts / "dp")
    _log.info(f"      {table_path} (content {table.content_hash[:12]})")

    step("learned artefacts (ADP value network, DQN and DDPG policies)")
    artefacts, skipped = find_artefacts(config, models, options)
    for name, why in skipped.items():
        _log.info(f"      {name}: skipped, {why}")
    stages.data.update(
        toolkit_version=__version__,
        config_source=config.source,
        cycles=list(options.cycles),
        value_table={"npz": str(table_path.resolve()), "content_hash": table.content_hash},
        artefacts={k: [str(p.resolve()) for p in v] for k, v in artefacts.items()},
        skipped=skipped,
    )
    stages.save()
    policies = [p for p in policy_names() if p not in skipped]
    artefact_key = {k: [file_sha256(p) for p in v] for k, v in artefacts.items()}

    step(f"closed-loop evaluation: {', '.join(policies)} x {len(options.cycles)} cycles x 2")
    eval_key = digest(base, table.content_hash, artefact_key, policies, list(options.cycles))
    stages.run(
        "evaluate",
        eval_key,
        [out / "results.json", out / "trajectories.npz"],
        lambda: _evaluate(config, models, policies, options),
    )

    step(f"C export (ecoacc-export) into {options.generated}/")
    export_key = digest(base, table.content_hash, artefact_key, policies)
    manifest = options.generated / "manifest.json"
    stages.run("export", export_key, [manifest], lambda: _export(config, options, policies))

    step("build: make (library, harness, ECU program)")
    _build(options)
    manifest_sha = file_sha256(manifest)

    step("scenario suite: every policy and its exported C (software in the loop)")
    stages.run(
        "scenarios",
        digest(manifest_sha, base, artefact_key, policies),
        [out / SCENARIOS_DIR / "scenarios.json"],
        lambda: _scenarios(config, options, policies),
    )

    step(f"FMUs (FMI 3.0 and 2.0) into {out / 'fmu'}/, closed loop through FMPy")
    stages.run(
        "fmu",
        digest(manifest_sha, toolkit, list(options.cycles)),
        [out / "fmu" / FMU_CHECKS],
        lambda: _fmus(config, models, options),
    )

    step("footprint (callgrind) beside the HiL runs over vcan0 (one core each)")
    with ThreadPoolExecutor(max_workers=1) as pool:
        footprint = None
        if options.footprint:
            footprint = pool.submit(
                stages.run,
                "footprint",
                digest(manifest_sha, toolkit),
                [out / "footprint.json"],
                lambda: _footprint(config, options),
            )
        else:
            _log.info("      footprint skipped (--no-footprint)")
        _hil_stage(config, options, stages, digest(manifest_sha, base, list(options.cycles)))
        if footprint is not None:
            footprint.result()

    step("report")
    path = write_report(out)
    _log.info(f"      {path}")
    return 0


def export_folder(config: Config, options: PipelineOptions) -> Path:
    """``options.generated``, else the checkout's ``generated/`` for the default
    configuration and ``<out>/generated`` for any other (the default car's stays as it is)."""
    if options.generated is not None:
        return options.generated
    folder = default_export_folder(config)
    return folder if folder == DEFAULT_EXPORT_FOLDER else options.out / "generated"


class _Progress:
    def __init__(self, total: int) -> None:
        self.total, self.k, self.started = total, 0, time.monotonic()

    def __call__(self, text: str) -> None:
        self.k += 1
        _log.info(f"[{self.k}/{self.total}] {text}  ({time.monotonic() - self.started:.0f} s)")


def find_artefacts(
    config: Config, models: Models, options: PipelineOptions
) -> tuple[dict[str, list[Path]], dict[str, str]]:
    """The metrics JSON of each learned policy's artefact(s); the reason for each one missing.

    With ``options.train`` the missing artefacts are trained now (the config's settings), as
    tasks of ``options.executor``: their DP tables, then the networks."""
    found: dict[str, list[Path]] = {}
    skipped: dict[str, str] = {}
    if options.train:
        needs = Needs()
        needs.add_artefacts(config, learned_names(), options.cycles, options.artifacts)
        where = folders(options.artifacts)
        outcome = run_phases(needs.phases(where), where, options.executor, True, "training")
        outcome.raise_failures()
    for name in learned_names():
        artefact = REGISTRY[name].artefact
        assert artefact is not None
        paths = []
        for cycles in artefact.training_sets(config, options.cycles):
            path = artefact.find(config, models, cycles, options.artifacts)
            if path is None:
                skipped[name] = (
                    f"no trained {name} model for this config (run '{artefact.train_command}', "
                    "or the pipeline with --train)"
                )
                break
            paths.append(path.with_suffix(".json"))
        else:
            found[name] = paths
    return found, skipped


def _evaluate(config: Config, models, policies: list[str], options: PipelineOptions) -> None:
    result = evaluate_sweep(
        policies,
        list(options.cycles),
        [p.value for p in EvalProtocol],
        config,
        options.artifacts,
        options.executor,
    )
    write_json_atomic(options.out / "results.json", result.rows)
    arrays = {
        f"{r.policy}|{r.cycle}|{r.protocol}|{key}": np.asarray(r.trajectory[key])
        for r in result.runs
        for key in TRAJECTORY_KEYS
    }
    write_atomic(options.out / "trajectories.npz", lambda tmp: _save_npz(tmp, arrays))
    _log.info("%s", text_table(result.rows, EVALUATION_COLUMNS))


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with path.open("wb") as f:
        np.savez_compressed(f, **arrays)


def _export(config: Config, options: PipelineOptions, policies: Sequence[str]) -> None:
    """The C of every evaluated policy that has a step function (the rest was skipped)."""
    request = ExportRequest(
        policies=tuple(p for p in exported_names() if p in policies), force=options.force
    )
    result = export_checked(config, options.artifacts, options.generated, request)
    for name, why in sorted(result.manifest["skipped"].items()):
        _log.info(f"      {name}: not exported, {why}")


#: The FMU stage's result: each FMU's size and its closed-loop check per cycle.
FMU_CHECKS = "fmu_checks.json"


def _fmus(config: Config, models: Models, options: PipelineOptions) -> None:
    """Every exported policy as an FMU of both versions, each driven through FMPy on every
    cycle against the exported C in the software loop."""
    folder = options.out / "fmu"
    for stale in folder.glob("*.fmu"):
        stale.unlink()
    checks = []
    for path in build_fmus(options.generated, folder, progress=lambda _: None):
        policy = path.stem.removeprefix("ecoacc_").removesuffix("_fmi2")
        runs = [
            fmu_closed_loop(path, options.generated, policy, cycle, models, config)
            for cycle in options.cycles
        ]
        same = all(r["identical_steps"] == r["steps"] and r["identical_trajectory"] for r in runs)
        _log.info(f"      {path.name}: {path.stat().st_size} bytes, closed loop identical: {same}")
        checks.append(
            {"fmu": path.name, "policy": policy, "bytes": path.stat().st_size, "runs": runs}
        )
    write_json_atomic(folder / FMU_CHECKS, checks)


def _scenarios(config: Config, options: PipelineOptions, policies: Sequence[str]) -> dict[str, Any]:
    """The shipped scenario suite for the evaluated policies and their exported C."""
    from .scenarios.suite import (  # deferred: the suite loads the exported C through ctypes
        SCENARIO_POLICIES,
        avoidable_collisions,
        load_scenarios,
        run_suite,
        summary_lines,
        write_suite,
    )

    names = [p for p in policies if p in SCENARIO_POLICIES]
    outcome = run_suite(
        load_scenarios(shipped_scenarios()),
        names,
        config,
        options.artifacts,
        c_export=options.generated,
        skip_missing=True,
    )
    write_suite(outcome, options.out / SCENARIOS_DIR)
    for line in summary_lines(outcome):
        _log.info("      %s", line)
    return {
        "runs": len(outcome.runs),
        "avoidable_collisions": len(avoidable_collisions(outcome.runs)),
    }


def _build(options: PipelineOptions) -> None:
    build = (options.out / "c-build").resolve()
    done = subprocess.run(
        ["make", "-s", "-C", str(options.generated), f"BUILD={build}", "all", "ecu"],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise EcoAccError(f"make failed in {options.generated}:\n{done.stdout}{done.stderr}")
    _log.info(f"      built into {build}/")


def _footprint(config: Config, options: PipelineOptions) -> None:
    rows, networks = footprint_inputs(options.generated, config, options.artifacts)
    footprints, data = footprint_report(options.generated, rows, networks)
    _log.info("%s", format_footprint(footprints))
    write_json_atomic(options.out / "footprint.json", data)


def _hil_stage(config: Config, options: PipelineOptions, stages: Stages, key: str) -> None:
    """The HiL runs, or the reason they cannot run here (recorded for the report)."""
    why_not = (
        "--no-hil" if not options.hil else hil_unavailable(config.hil.channel, config.hil.interface)
    )
    if why_not is None:
        stages.run("hil", key, [options.out / "hil"], lambda: _hil(config, options))
    else:
        _log.info(f"      HiL skipped: {why_not}")
        stages.record("hil", {"skipped": why_not})


def _hil(config: Config, options: PipelineOptions) -> dict[str, Any]:
    """Every exported policy on every cycle over vcan0 (in user-mode Linux where needed)."""
    manifest = json.loads((options.generated / "manifest.json").read_text(encoding="utf-8"))
    out_dir = options.out / "hil"
    for stale in out_dir.glob("hil-*.json"):
        stale.unlink()
    batch = HilBatch(
        tuple(step_policies(manifest)), tuple(options.cycles), options.generated, out_dir=out_dir
    )
    rows = run_hil_batch(config, batch, on_row=_print_hil_line)
    return {"runs": [result_name(r["policy"], r["cycle"]) for r in rows]}


def _print_hil_line(row: dict[str, Any]) -> None:
    agreement = row["sil_agreement"]
    _log.info(
        f"      hil {row['policy']} {row['cycle']}: {row['km_per_kWh']:.4f} km/kWh, "
        f"{row['collisions']} collisions, SIL {agreement['identical_steps']}/"
        f"{agreement['steps_compared']} identical"
    )
