"""Train, export, validate and find the RL policy artefacts.

``<algo>-<training cycles>-<settings hash>.onnx`` with ``.json`` (episode log,
training time and throughput, ONNX validation, metadata), ``_rewards.png``
(episodic rewards, the paper's Fig. "Episodic rewards") and ``.toml`` (the
config it was trained with). The settings hash covers everything that changes
what is learnt (the ``[rl]`` keys, the vehicle, motor, constraints, simulation and
validation sections), so a changed config never picks up a stale model. Shipped models
(package data) are used first, then the artefacts folder, else training.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import logging
from pathlib import Path
from typing import Any

from .. import __version__
from ..config import RL_TABLE_TEACHERS, Config, config_to_toml, hashed_fields
from ..fileio import write_json_atomic, write_text_atomic
from ..resources import shipped_rl_models_dir
from .agents import TrainingResult, action_kind, train_agent
from .env import OBSERVATION_NAMES, EcoAccEnv
from .evaluation import ENDED_BY_WORDS
from .onnx_export import (
    OUTPUT_NAMES,
    OnnxForcePolicyModel,
    export_policy_onnx,
    validate_policy_onnx,
)

_log = logging.getLogger(__name__)

#: [rl] keys that do not change the trained policy.
#: (``training`` changes a per-cycle agent's teacher, ``teacher_chain``)
_NON_LEARNING_KEYS = ("checkpoint_episodes", "torch_threads", "train_cycles")
_LEARNING_SECTIONS = ("vehicle", "motor", "constraints", "simulation", "validation")
#: the environment steps at the control period: the HiL plant's sub-steps change nothing learnt;
#: a DP teacher's table is fitted to the agent's own training cycles, not to [dp]'s
_NON_LEARNING_SECTION_KEYS = {
    "simulation": ("plant_substeps",),
    "dp": ("training", "train_cycles"),
}


def settings_hash(config: Config) -> str:
    """8 hex digits over the settings that change the learnt policy (a DP teacher's too)."""
    rl = {k: v for k, v in hashed_fields("rl", config.rl).items() if k not in _NON_LEARNING_KEYS}
    learning = _LEARNING_SECTIONS + _teacher_sections(config.rl.teacher)
    sections = {
        name: {
            k: v
            for k, v in hashed_fields(name, getattr(config, name)).items()
            if k not in _NON_LEARNING_SECTION_KEYS.get(name, ())
        }
        for name in learning
    }
    text = json.dumps({"rl": rl, **sections}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _teacher_sections(teacher: str) -> tuple[str, ...]:
    """The sections a teacher reads beside ``[rl]``."""
    if teacher in RL_TABLE_TEACHERS:
        return ("dp",)
    return ("idm",) if teacher == "idm" else ()


def model_stem(algo: str, train_cycles: tuple[str, ...], config: Config) -> str:
    return f"{algo}-{'+'.join(sorted(train_cycles))}-{settings_hash(config)}"


def train_rl_model(
    algo: str,
    config: Config,
    train_cycles: tuple[str, ...],
    folder: str | Path,
    episodes: int | None = None,
    progress: bool = True,
    tables_dir: str | Path | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Train with SB3, export the policy as ONNX, validate it; returns the path and report.

    A DP teacher's table is found or solved in ``tables_dir`` (default: ``dp`` beside
    ``folder``, where the other stages keep theirs)."""
    # deferred: matplotlib (plots), loaded only to draw
    from ..plots import plot_episode_rewards

    folder = Path(folder)
    episodes = episodes or config.rl.episodes
    if episodes != config.rl.episodes:
        config = config.replace(rl=dataclasses.replace(config.rl, episodes=episodes))
    stem = model_stem(algo, train_cycles, config)
    result = train_agent(
        algo,
        config,
        train_cycles,
        episodes,
        checkpoint_dir=folder / "checkpoints" / stem,
        tensorboard_dir=folder / "tensorboard" if _tensorboard_installed() else None,
        progress=progress,
        tables_dir=Path(tables_dir) if tables_dir is not None else folder.parent / "dp",
    )
    env = EcoAccEnv(config, train_cycles, action_kind(algo))
    metadata = onnx_metadata(algo, env, train_cycles, config, result)
    onnx_path = export_policy_onnx(algo, result.agent, env, folder / f"{stem}.onnx", metadata)
    validation = validate_policy_onnx(algo, result.agent, env, onnx_path, seed=config.rl.seed)
    summary = {
        "onnx": onnx_path.name,
        "metadata": metadata,
        "training": {
            "episodes": len(result.log.returns),
            "env_steps": result.env_steps,
            "seconds": result.seconds,
            "env_steps_per_second": result.steps_per_second,
            "stopped_by": result.stopped_by,
            "best_evaluated_episode": result.best_episode,
            "objective": result.objective,
        },
        "pretraining": result.pretraining,
        "evaluations": result.evaluations,
        "onnx_validation": validation,
        "episodes": result.log.as_dict(),
    }
    write_json_atomic(folder / f"{stem}.json", summary)
    write_text_atomic(folder / f"{stem}.toml", config_to_toml(config))
    warning = kept_policy_warning(stem, result.best_episode, result.evaluations)
    if warning is not None:
        _log.warning(warning)
    result.agent.save(folder / "checkpoints" / stem / "final.zip")
    plot_episode_rewards(
        result.log, f"{algo.upper()} on {', '.join(train_cycles)}", folder / f"{stem}_rewards.png"
    )
    return onnx_path, summary


def kept_policy_warning(
    stem: str, kept_episode: int, evaluations: list[dict[str, Any]]
) -> str | None:
    """One line when the kept policy does not finish every validation trip, or drives them
    on more energy per km than the front car (a score below 1); else None."""
    kept = next((e for e in evaluations if e["episode"] == kept_episode), None)
    if kept is None or kept["score"] >= 1.0:
        return None
    unfinished = [
        f"{c['cycle']} ({ENDED_BY_WORDS.get(c['ended_by'], c['ended_by'])})"
        for c in kept["cycles"]
        if c["ended_by"] != "trip done"
    ]
    if unfinished:
        return (
            f"{stem}: the kept policy (episode {kept_episode}) does not finish the validation "
            f"trip of {', '.join(unfinished)}; no candidate did better"
        )
    return (
        f"{stem}: the kept policy (episode {kept_episode}) drives the validation trips at "
        f"{kept['score']:.2f} of the front car's km/kWh, below the front car; no candidate "
        "that finishes them did better"
    )


def _tensorboard_installed() -> bool:
    """TensorBoard logs are written when the optional ``tensorboard`` package is there."""
    return importlib.util.find_spec("tensorboard") is not None


def onnx_metadata(
    algo: str,
    env: EcoAccEnv,
    train_cycles: tuple[str, ...],
    config: Config,
    result: TrainingResult,
) -> dict[str, Any]:
    low = env.observation_space.low * env.scaling.divisors
    high = env.observation_space.high * env.scaling.divisors
    decoding = (
        {"force_levels_N": list(env.decoder.levels_N)}
        if algo == "dqn"
        else {
            "motor_force_scale_N": env.decoder.motor_force_scale_N,
            "brake_force_max_N": env.decoder.brake_force_max_N,
        }
    )
    returns = result.log.returns
    tail = returns[-min(len(returns), 50) :]
    return {
        "kind": f"ecoacc.rl_{algo}_policy",
        "algorithm": algo,
        "inputs": "obs[4] = " + ", ".join(OBSERVATION_NAMES) + " (physical units)",
        "outputs": (
            "forces_N[2] = motor force F_m, friction brake force F_b"
            if algo == "ddpg"
            else "net_force_N[1] = net wheel force, split into F_m, F_b by the caller"
        ),
        "output_name": OUTPUT_NAMES[algo],
        "input_ranges": {
            name: [float(a), float(b)]
            for name, a, b in zip(OBSERVATION_NAMES, low, high, strict=True)
        },
        "observation_divisors": [float(d) for d in env.scaling.divisors],
        **decoding,
        "train_cycles": list(train_cycles),
        "episodes": len(returns),
        "seed": config.rl.seed,
        "settings_hash": settings_hash(config),
        "mean_return_last_episodes": float(sum(tail) / len(tail)) if tail else None,
        "toolkit_version": __version__,
    }


def find_rl_model(
    algo: str, train_cycles: tuple[str, ...], config: Config, folder: str | Path
) -> Path | None:
    """A model trained with these settings on these cycles: shipped first, then ``folder``."""
    name = f"{model_stem(algo, train_cycles, config)}.onnx"
    for candidate in (shipped_rl_models_dir(), Path(folder)):
        if (candidate / name).is_file():
            return candidate / name
    return None


def ensure_rl_model(
    algo: str,
    config: Config,
    train_cycles: tuple[str, ...],
    folder: str | Path,
    progress: bool = True,
) -> OnnxForcePolicyModel:
    """The policy for these settings: found, or trained now (can take long) and saved."""
    path = find_rl_model(algo, train_cycles, config, folder)
    if path is None:
        _log.info(
            "no %s model for %s with these settings: training %d episodes "
            "(see 'ecoacc rl train --help')",
            algo,
            "+".join(train_cycles),
            config.rl.episodes,
        )
        path, _ = train_rl_model(algo, config, train_cycles, folder, progress=progress)
    return OnnxForcePolicyModel(path)
