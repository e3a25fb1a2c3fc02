"""The RL results over seeds: is a method better, or was its seed lucky?

For each algorithm and each of N seeds (``[rl] seed``, ``seed + 1``, ...) the models of a
training protocol (one on all cycles, one per cycle, or one per cycle left out) are found
(shipped, or in the artifacts folder) or trained, as executor tasks; each drives the
cycles it is evaluated on, and each cycle's oracle is run once. Per algorithm and cycle the
study gives the mean, standard deviation (over seeds, ``ddof = 1``), minimum and maximum of
the ratio to the front vehicle and of the oracle share, and how many seeds' RL phase ended
with a policy that its own greedy evaluations scored above the DAgger clone it started from
(``best_evaluated_episode > 0`` in the model's report). The shipped models are not changed:
a seed whose model is shipped uses it.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import Config
from ..cycles import load_cycle, select_training_cycles
from ..executor import LOCAL, ExecutorOptions
from ..fileio import save_figure_atomic, write_json_atomic, write_text_atomic
from ..rl.artifact import find_rl_model, model_stem
from ..rl.evaluation import training_objective
from ..simulation.metrics import oracle_gain_share
from ..sweep import EvalJob, evaluate_jobs, rl_config

PROTOCOLS = {"all-cycles": "all", "per-cycle": "per-cycle", "leave-one-out": "leave-one-out"}
STATISTICS = ("mean", "std", "min", "max")


@dataclass(frozen=True)
class StudyOptions:
    algos: tuple[str, ...]
    seeds: int
    protocol: str  # a key of PROTOCOLS
    eval_protocol: str = "trip"
    episodes: int | None = None
    executor: ExecutorOptions = LOCAL


def seed_config(config: Config, protocol: str, seed: int, episodes: int | None) -> Config:
    """The config of one seed's models: ``[rl] training`` of the protocol, ``[rl] seed``."""
    rl = dataclasses.replace(config.rl, training=PROTOCOLS[protocol], seed=seed)
    return rl_config(config.replace(rl=rl), episodes)


def run_rl_study(
    config: Config, options: StudyOptions, artifacts: Path, progress: bool = True
) -> dict[str, Any]:
    """Train what is missing, evaluate every model; the runs and the statistics."""
    cycles = list(config.rl.train_cycles)
    seeds = [config.rl.seed + k for k in range(options.seeds)]
    jobs = [
        EvalJob(f"reference:{c}", config, ("front", "oracle"), load_cycle(c), options.eval_protocol)
        for c in cycles
    ]
    for seed in seeds:
        seeded = seed_config(config, options.protocol, seed, options.episodes)
        jobs += [
            EvalJob(
                f"seed {seed}:{c}",
                seeded,
                options.algos,
                load_cycle(c),
                options.eval_protocol,
                with_oracle=False,
            )
            for c in cycles
        ]
    evaluations, outcome = evaluate_jobs(jobs, artifacts, options.executor, progress)
    outcome.raise_failures()
    references = {c: {r["policy"]: r for r in evaluations[f"reference:{c}"].rows} for c in cycles}
    runs = []
    for seed in seeds:
        seeded = seed_config(config, options.protocol, seed, options.episodes)
        for cycle in cycles:
            ref = references[cycle]
            for row in evaluations[f"seed {seed}:{cycle}"].rows:
                algo = row["policy"]
                rl = seeded.rl
                train = select_training_cycles(rl.train_cycles, rl.training, cycle)
                report = _model_report(algo, train, seeded, artifacts)
                runs.append(
                    {
                        "algo": algo,
                        "seed": seed,
                        "cycle": cycle,
                        "train_cycles": list(train),
                        "model": model_stem(algo, train, seeded),
                        "ratio_vs_front_pct": row["ratio_vs_front_pct"],
                        "oracle_gain_share": oracle_gain_share(row, ref["front"], ref["oracle"]),
                        "collisions": row["collisions"],
                        "rl_beat_dagger": _rl_beat_dagger(report),
                        "rl_beat_dagger_objective": _objective_beat_dagger(report),
                        "toolkit_version": report["metadata"].get("toolkit_version"),
                    }
                )
    return {
        "protocol": options.protocol,
        "eval_protocol": options.eval_protocol,
        "algos": list(options.algos),
        "seeds": seeds,
        "episodes": seed_config(config, options.protocol, seeds[0], options.episodes).rl.episodes,
        "runs": runs,
        "summary": summarise(runs),
        "toolkit_versions": toolkit_versions(runs),
    }


def _model_report(
    algo: str, train: tuple[str, ...], config: Config, artifacts: Path
) -> dict[str, Any]:
    """The training report (JSON beside the ONNX) of the model these settings evaluate."""
    path = find_rl_model(algo, train, config, artifacts / "rl")
    assert path is not None, "evaluated, so found"
    return json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))


def _rl_beat_dagger(report: dict[str, Any]) -> bool | None:
    """Whether the RL phase's best policy scored above its DAgger start (None: no teacher)."""
    if not report.get("pretraining"):
        return None
    return report["training"]["best_evaluated_episode"] > 0


def _objective_beat_dagger(report: dict[str, Any]) -> bool | None:
    """Whether the kept policy's training objective (:func:`training_objective` of its
    recorded training trips) is above the DAgger clone's; None where the report does not
    record them (no teacher, or a model from before the measurement)."""
    pre = report.get("pretraining")
    kept_episode = report["training"]["best_evaluated_episode"]
    if not pre or pre.get("best_round") is None:
        return None
    clone = training_objective(pre["rounds"][pre["best_round"]].get("greedy", {}))
    if clone is None:
        return None
    if kept_episode == 0:
        return False  # the clone was kept
    kept = next(e for e in report["evaluations"] if e["episode"] == kept_episode)
    value = training_objective(kept)
    return None if value is None else value > clone


def describe(values: Sequence[float]) -> dict[str, float | None]:
    """Mean, sample standard deviation (0 for one value), minimum and maximum."""
    values = [v for v in values if v is not None]
    if not values:
        return dict.fromkeys(STATISTICS)
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "min": min(values),
        "max": max(values),
    }


def summarise(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (algorithm, cycle): the statistics over the seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for run in runs:
        groups.setdefault((run["algo"], run["cycle"]), []).append(run)
    rows = []
    for (algo, cycle), group in groups.items():
        beat = [r["rl_beat_dagger"] for r in group if r["rl_beat_dagger"] is not None]
        on_objective = [
            r["rl_beat_dagger_objective"]
            for r in group
            if r.get("rl_beat_dagger_objective") is not None
        ]
        rows.append(
            {
                "algo": algo,
                "cycle": cycle,
                "seeds": len(group),
                "ratio_vs_front_pct": describe([r["ratio_vs_front_pct"] for r in group]),
                "oracle_gain_share": describe([r["oracle_gain_share"] for r in group]),
                "collisions": sum(r["collisions"] for r in group),
                "rl_beat_dagger": sum(beat),
                "with_teacher": len(beat),
                "rl_beat_dagger_objective": sum(on_objective),
                "with_objective": len(on_objective),
            }
        )
    return rows


def markdown(study: dict[str, Any]) -> str:
    """The statistics as a Markdown table."""
    head = (
        f"# RL over seeds: {study['protocol']} models, {study['eval_protocol']} protocol\n\n"
        f"Seeds {', '.join(map(str, study['seeds']))}; {study['episodes']} episodes. Ratio: "
        "km/kWh in % of the front vehicle; oracle share: the share of the oracle's saving. "
        "RL > DAgger: seeds whose RL phase ended above the DAgger clone it started from, on the "
        "ranking cycles (validation) and on the training objective (the mean ratio to the front "
        "car of greedy trips on the training cycles, both protocols)."
        f"{versions_note(study)}\n\n"
        "| algorithm | cycle | ratio mean ± std [%] | ratio min - max [%] | oracle share "
        "mean ± std | oracle share min - max | RL > DAgger, validation | RL > DAgger, "
        "objective | collisions (all seeds) |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in study["summary"]:
        r, s = row["ratio_vs_front_pct"], row["oracle_gain_share"]
        objective = _count(row, "rl_beat_dagger_objective", "with_objective")
        lines.append(
            f"| {row['algo']} | {row['cycle']} | {_pm(r, '.1f')} | {_range(r, '.1f')} | "
            f"{_pm(s, '.3f')} | {_range(s, '.3f')} | {row['rl_beat_dagger']} of "
            f"{row['with_teacher']} | {objective} | {row['collisions']} |"
        )
    return head + "\n".join(lines) + "\n"


def _count(row: dict[str, Any], key: str, of: str) -> str:
    """``k of n``, or a dash where nothing was measured (a summary from before the key)."""
    return f"{row[key]} of {row[of]}" if row.get(of) else "-"


def toolkit_versions(runs: Sequence[dict[str, Any]]) -> dict[str, list[int]]:
    """The toolkit version that trained each seed's models (a shipped model can predate the
    code that trains the others)."""
    seeds: dict[str, set[int]] = {}
    for run in runs:
        seeds.setdefault(str(run.get("toolkit_version")), set()).add(run["seed"])
    return {version: sorted(s) for version, s in sorted(seeds.items())}


def versions_note(study: dict[str, Any]) -> str:
    """A sentence naming the toolkit versions of the models, where they differ."""
    versions = toolkit_versions(study["runs"])
    if len(versions) < 2:
        return ""
    parts = [f"{v} (seeds {', '.join(map(str, s))})" for v, s in versions.items()]
    return " Models trained by toolkit " + "; ".join(parts) + "."


def _pm(stats: dict[str, Any], fmt: str) -> str:
    if stats["mean"] is None:
        return "-"
    return f"{stats['mean']:{fmt}} ± {stats['std']:{fmt}}"


def _range(stats: dict[str, Any], fmt: str) -> str:
    if stats["mean"] is None:
        return "-"
    return f"{stats['min']:{fmt}} - {stats['max']:{fmt}}"


def spread_figure(study: dict[str, Any], path: Path) -> Path:
    """Per cycle: each seed's ratio and oracle share (points; x: a run with a collision),
    the mean ± std (bar)."""
    # deferred: matplotlib, loaded only to draw
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after the backend is chosen

    cycles = sorted({r["cycle"] for r in study["runs"]})
    algos = study["algos"]
    fig, axes = plt.subplots(2, 1, figsize=(1.6 + 1.8 * len(cycles) * len(algos), 7.0))
    for ax, key, label in (
        (axes[0], "ratio_vs_front_pct", "km/kWh [% of the front vehicle]"),
        (axes[1], "oracle_gain_share", "oracle share"),
    ):
        for k, algo in enumerate(algos):
            for c, cycle in enumerate(cycles):
                x = c * (len(algos) + 1) + k
                runs = [
                    r
                    for r in study["runs"]
                    if r["algo"] == algo and r["cycle"] == cycle and r[key] is not None
                ]
                if not runs:
                    continue
                stats = describe([r[key] for r in runs])
                for crashed, marker in ((False, "o"), (True, "x")):
                    values = [r[key] for r in runs if (r["collisions"] > 0) == crashed]
                    ax.scatter([x] * len(values), values, s=16, marker=marker, color=f"C{k}")
                ax.errorbar(
                    x + 0.25,
                    stats["mean"],
                    yerr=stats["std"],
                    fmt="_",
                    color=f"C{k}",
                    capsize=4,
                    label=algo.upper() if c == 0 else None,
                )
        ax.set_xticks([c * (len(algos) + 1) + (len(algos) - 1) / 2 for c in range(len(cycles))])
        ax.set_xticklabels(cycles)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[0].set_title(
        f"RL over {len(study['seeds'])} seeds: {study['protocol']} models, "
        f"{study['eval_protocol']} protocol (points: seeds, x with a collision; bars: mean ± std)"
    )
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)
    return path


def seed_summary(study: dict[str, Any]) -> dict[str, Any]:
    """The study without its runs: what the report needs to place it under a run's rows
    (the first seed's model stems) and the statistics."""
    first = study["seeds"][0]
    slim = {k: study[k] for k in ("protocol", "eval_protocol", "algos", "seeds", "episodes")}
    slim["first_seed_models"] = sorted({r["model"] for r in study["runs"] if r["seed"] == first})
    slim["toolkit_versions"] = study.get("toolkit_versions", toolkit_versions(study["runs"]))
    slim["summary"] = study["summary"]
    return slim


def write_seed_summary(study: dict[str, Any], path: Path) -> Path:
    """Put the study's :func:`seed_summary` into the summary file ``path`` (a JSON object of
    ``{"studies": [...]}``), replacing the entry of the same protocol and evaluation protocol."""
    summary = seed_summary(study)
    document: dict[str, Any] = {"studies": []}
    if path.is_file():
        document = json.loads(path.read_text(encoding="utf-8"))
    same = (summary["protocol"], summary["eval_protocol"])
    kept = [s for s in document["studies"] if (s["protocol"], s["eval_protocol"]) != same]
    document["studies"] = sorted(
        [*kept, summary], key=lambda s: (s["protocol"], s["eval_protocol"])
    )
    return write_json_atomic(path, document)


def write_rl_study(study: dict[str, Any], out: Path) -> dict[str, Path]:
    """``rl_study.json``, ``rl_study.md`` (with the figure) and ``rl_study.png``."""
    paths = {"json": out / "rl_study.json", "markdown": out / "rl_study.md"}
    write_json_atomic(paths["json"], study)
    paths["figure"] = spread_figure(study, out / "rl_study.png")
    text = markdown(study) + "\n![spread over the seeds](rl_study.png)\n"
    write_text_atomic(paths["markdown"], text)
    return paths
