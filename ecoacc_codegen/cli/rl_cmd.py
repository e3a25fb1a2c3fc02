"""``ecoacc rl train``: train DQN / DDPG with Stable-Baselines3 and export ONNX policies."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..config import TRAINING_MODES, load_config
from ..cycles import select_training_cycles
from ..errors import EcoAccError
from ..policies import PolicyKind, names_of
from .common import (
    add_artifacts_argument,
    add_executor_arguments,
    add_out_argument,
    executor_options,
    split_names,
)

ALGOS = names_of(PolicyKind.POLICY_NETWORK)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "rl",
        help="reinforcement learning: DQN and DDPG agents",
        description="Reinforcement learning (paper section V-C) with Stable-Baselines3.",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    train = actions.add_parser(
        "train",
        parents=[common],
        help="train agents, export and validate their ONNX policies",
        description="Train on episodes drawn from the training cycles ([rl] hyper-parameters), "
        "export the policy as ONNX (observation scaling and force decoding inside), validate "
        "it against the SB3 policy with onnxruntime and plot the episodic rewards. "
        "Writes <algo>-<cycles>-<settings>.onnx/.json/.toml/_rewards.png, checkpoints and "
        "TensorBoard logs under --out. Every (algorithm, training set) is a task (--executor "
        "ray: side by side, their DP teachers' tables first); a model already shipped or in "
        "--out is not trained again.",
        epilog="Example: ecoacc rl train --algo ddpg --protocol leave-one-out --episodes 200",
    )
    train.add_argument(
        "--algo", required=True, metavar="NAMES", help="dqn, ddpg or both (comma-separated)"
    )
    train.add_argument(
        "--train-cycles",
        metavar="NAMES",
        help="cycles episodes are drawn from (default: [rl] train_cycles)",
    )
    train.add_argument(
        "--protocol",
        choices=TRAINING_MODES,
        default="all",
        help="all: one model on the training cycles; leave-one-out: one model per cycle left "
        "out (the honest protocol's models); per-cycle: one model per cycle, trained on it "
        "alone (the paper's one agent per scenario)",
    )
    train.add_argument(
        "--episodes", type=int, metavar="N", help="training episodes (default: [rl] episodes)"
    )
    add_out_argument(train, str(Path("artifacts") / "rl"))
    train.add_argument(
        "--tables",
        default=str(Path("artifacts") / "dp"),
        metavar="DIR",
        help="where a DP teacher's value table is found or solved ([rl] teacher; default: "
        "%(default)s, as ecoacc dp solve)",
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(train)
    train.set_defaults(handler=_train)
    study = actions.add_parser(
        "study",
        parents=[common],
        help="the RL results over seeds: mean, spread, RL phase against its DAgger start",
        description="For each algorithm, N seeds ([rl] seed, seed + 1, ...) of the "
        "protocol's models (all-cycles: one model; per-cycle: one per cycle; leave-one-out: "
        "one per cycle left out), found (shipped or in --artifacts/rl) or trained as tasks, "
        "each evaluated on its cycles. Per algorithm and cycle: mean, standard deviation, "
        "minimum and maximum of the ratio to the front vehicle and of the oracle share, and "
        "how many seeds' RL phase ended above the DAgger clone it started from. Writes "
        "rl_study.md, rl_study.json and rl_study.png (the spread) to --out.",
        epilog="Example: ecoacc rl study --algo dqn,ddpg --seeds 5 --protocol per-cycle "
        "--executor ray",
    )
    study.add_argument(
        "--algo", required=True, metavar="NAMES", help="dqn, ddpg or both (comma-separated)"
    )
    study.add_argument(
        "--seeds", type=int, required=True, metavar="N", help="seeds per model (at least 1)"
    )
    study.add_argument(
        "--protocol",
        choices=("all-cycles", "per-cycle", "leave-one-out"),
        default="all-cycles",
        help="which models (default: %(default)s)",
    )
    study.add_argument(
        "--eval-protocol",
        choices=("trip", "paper"),
        default="trip",
        help="the evaluation's protocol (default: %(default)s)",
    )
    study.add_argument(
        "--episodes", type=int, metavar="N", help="training episodes (default: [rl] episodes)"
    )
    add_out_argument(study, str(Path("results") / "rl_study"))
    study.add_argument(
        "--summary",
        metavar="FILE.json",
        help="also put the statistics (no runs) into this seed summary, replacing its entry "
        "of the same protocols; the report reads ecoacc_codegen/data/rl_seeds.json for the "
        "README's rows over the seeds when no study folder is beside the results",
    )
    add_artifacts_argument(study)
    add_executor_arguments(study)
    study.set_defaults(handler=_study)


def _train(args: argparse.Namespace) -> int:
    # deferred: torch, SB3 (rl), loaded only for the command that runs
    from ..rl.artifact import model_stem
    from ..sweep import DP, RL, rl_config, rl_tasks, run_phases, table_tasks, teacher_tables

    config = load_config(args.config)
    algos = split_names(args.algo)
    for algo in algos:
        if algo not in ALGOS:
            raise EcoAccError(f"unknown algorithm '{algo}' (known: {', '.join(ALGOS)})")
    if args.episodes is not None and args.episodes <= 0:
        raise EcoAccError(f"--episodes must be > 0, got {args.episodes}")
    cycles = tuple(split_names(args.train_cycles)) if args.train_cycles else config.rl.train_cycles
    config = config.replace(
        rl=dataclasses.replace(config.rl, train_cycles=cycles, training=args.protocol)
    )
    sets = (
        [cycles]
        if args.protocol == "all"
        else [select_training_cycles(cycles, args.protocol, name) for name in cycles]
    )
    config = rl_config(config, args.episodes)
    where = {DP: Path(args.tables), RL: Path(args.out)}
    jobs = [(algo, config, train_set) for algo in algos for train_set in sets]
    missing = {t.key for t in rl_tasks(jobs, where)}
    for algo, _, train_set in jobs:
        if model_stem(algo, train_set, config) not in missing:
            print(f"{algo} on {', '.join(train_set)}: shipped or in {args.out} already, reused")
    jobs = [j for j in jobs if model_stem(j[0], j[2], config) in missing]
    tasks = []

    def models() -> list:  # listed once the teachers' tables are written: they travel too
        tasks.extend(rl_tasks(jobs, where))
        return tasks

    tables = [t for _, c, s in jobs for t in teacher_tables(c, s)]
    phases = [lambda: table_tasks(tables, where[DP]), models]
    outcome = run_phases(phases, where, executor_options(args), not args.no_progress, "rl train")
    for task in tasks:
        if task.key in outcome.outputs:
            algo, _, train_set = task.args
            print(f"{algo}: trained on {', '.join(train_set)}")
            _print_summary(Path(args.out) / f"{task.key}.onnx", outcome.value(task.key))
    outcome.raise_failures()
    return 0


def _study(args: argparse.Namespace) -> int:
    # deferred: torch, SB3 (rl), loaded only for the command that runs
    from ..studies.rl_seeds import StudyOptions, run_rl_study, write_rl_study, write_seed_summary

    algos = tuple(split_names(args.algo))
    for algo in algos:
        if algo not in ALGOS:
            raise EcoAccError(f"unknown algorithm '{algo}' (known: {', '.join(ALGOS)})")
    if args.seeds < 1:
        raise EcoAccError(f"--seeds must be >= 1, got {args.seeds}")
    if args.episodes is not None and args.episodes <= 0:
        raise EcoAccError(f"--episodes must be > 0, got {args.episodes}")
    options = StudyOptions(
        algos, args.seeds, args.protocol, args.eval_protocol, args.episodes, executor_options(args)
    )
    study = run_rl_study(load_config(args.config), options, Path(args.artifacts), not args.quiet)
    paths = write_rl_study(study, Path(args.out))
    print(paths["markdown"].read_text(encoding="utf-8"))
    print(f"wrote {paths['markdown']}, {paths['json']} and {paths['figure']}")
    if args.summary:
        print(f"updated {write_seed_summary(study, Path(args.summary))}")
    return 0


def _print_summary(path: Path, summary: dict) -> None:
    tr, check = summary["training"], summary["onnx_validation"]
    ended = summary["episodes"]["ended_by"]
    pre = summary.get("pretraining")
    if pre:
        last = pre["rounds"][-1]
        print(
            f"  teacher {pre['teacher']}: {len(pre['rounds'])} DAgger rounds, "
            f"{last['labelled_states']} labelled states, {pre['transitions']} transitions "
            f"in the replay buffer"
        )
    print(
        f"  {tr['episodes']} episodes, {tr['env_steps']} env steps in {tr['seconds']:.0f} s "
        f"({tr['env_steps_per_second']:.0f} steps/s); last 50 episodes: "
        f"{ended[-50:].count('cycle end')} completed, {ended[-50:].count('collision')} "
        f"collisions, {ended[-50:].count('gap lost')} gap lost; best greedy evaluation at "
        f"episode {tr['best_evaluated_episode']}"
    )
    mismatch = check.get("action_mismatches")
    extra = f", {mismatch} action mismatches" if mismatch is not None else ""
    print(
        f"  onnxruntime vs SB3 on {check['observations']} observations: max abs "
        f"{check['max_abs_error_N']:.3g} N{extra}"
    )
    print(f"  wrote {path} (+ .json, .toml, _rewards.png)")
