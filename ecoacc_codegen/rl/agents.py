"""DQN and DDPG agents (Stable-Baselines3) with the paper's hyper-parameters as defaults.

Every hyper-parameter comes from ``[rl]``; the training loop is SB3's. One
callback counts episodes (training stops after ``episodes``), records each
episode's return and outcome, shows a progress bar and writes checkpoints.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import DDPG, DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import polyak_update

from ..config import Config, RlConfig
from ..progress import progress_bar
from ..simulation.validation import ranking_cycles
from .demonstrations import TeacherLabels, make_teacher, pretrain
from .env import EcoAccEnv
from .evaluation import candidate_figures, evaluate_greedy, front_km_per_kwh

ALGORITHMS = ("dqn", "ddpg")


class _TeacherRegularised:
    """After each batch of SB3's own updates, as many steps on the teacher's labels (none
    while ``teacher`` is unset: training from scratch, or a weight of 0)."""

    teacher: TeacherLabels | None = None

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        super().train(gradient_steps, batch_size)  # type: ignore[misc]
        if self.teacher is not None and self._teacher_steps():
            for _ in range(gradient_steps):
                self.teacher.step(self, batch_size)

    def _teacher_steps(self) -> bool:
        """Whether the teacher's labels take steps of their own after SB3's updates."""
        return True

    def _excluded_save_params(self) -> list[str]:
        # the labels are training data, not part of the agent: checkpoints stay small
        return [*super()._excluded_save_params(), "teacher"]  # type: ignore[misc]


class _Dqn(_TeacherRegularised, DQN):
    """SB3's DQN, with DQfD's margin loss on the teacher's labels during the RL phase."""


class _Ddpg(_TeacherRegularised, DDPG):
    """SB3's DDPG with separate actor and critic learning rates (the paper lists both), and
    the actor pulled toward the teacher's actions during the RL phase.

    With ``q_weight`` > 0 the actor's loss is TD3+BC's (Fujimoto and Gu 2021):
    ``-q_weight * Q(s, pi(s)) / mean|Q|`` on the replay batch plus the teacher's squared
    error on a batch of its labels, in one step; the critic's scale then no longer decides
    how far one update moves the actor from the teacher."""

    def __init__(
        self, *args: Any, actor_lr: float, critic_lr: float, q_weight: float, **kwargs: Any
    ) -> None:
        self.actor_lr, self.critic_lr, self.q_weight = actor_lr, critic_lr, q_weight
        super().__init__(*args, learning_rate=critic_lr, **kwargs)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        if self.teacher is None or self.q_weight <= 0.0:
            super().train(gradient_steps, batch_size)
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size)
            self._critic_step(data)
            if self._n_updates % self.policy_delay == 0:
                self._actor_step(data.observations, batch_size)
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

    def _critic_step(self, data: Any) -> None:
        """SB3's DDPG critic update (no target-policy noise, one critic)."""
        discounts = data.discounts if data.discounts is not None else self.gamma
        with torch.no_grad():
            next_q = self.critic_target.q1_forward(
                data.next_observations, self.actor_target(data.next_observations)
            )
            target_q = data.rewards + (1 - data.dones) * discounts * next_q
        loss = sum(F.mse_loss(q, target_q) for q in self.critic(data.observations, data.actions))
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()

    def _actor_step(self, observations: torch.Tensor, batch_size: int) -> None:
        """TD3+BC: the critic's normalised value plus the teacher's squared error."""
        q = self.critic.q1_forward(observations, self.actor(observations))
        scale = self.q_weight / q.abs().mean().detach().clamp(min=1e-6)
        obs, label = self.teacher.sample(batch_size)
        imitation = F.mse_loss(self.actor(obs), label)
        loss = -scale * q.mean() + self.teacher.weight * imitation
        self.actor.optimizer.zero_grad()
        loss.backward()
        self.actor.optimizer.step()

    def _teacher_steps(self) -> bool:
        return self.q_weight <= 0.0

    def _update_learning_rate(self, optimizers: Any) -> None:
        for group in self.actor.optimizer.param_groups:
            group["lr"] = self.actor_lr
        for group in self.critic.optimizer.param_groups:
            group["lr"] = self.critic_lr
        self.logger.record("train/learning_rate", self.critic_lr)


def action_kind(algo: str) -> str:
    """DQN needs discrete actions (net-force levels); DDPG acts on (F_m, F_b)."""
    if algo not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, not {algo!r}")
    return "discrete" if algo == "dqn" else "continuous"


def build_agent(
    algo: str, env: EcoAccEnv, config: Config, tensorboard_dir: Path | None = None
) -> BaseAlgorithm:
    """A fresh SB3 agent for ``env`` with the ``[rl]`` hyper-parameters."""
    rl = config.rl
    critic = [rl.critic_units] * rl.critic_layers
    common: dict[str, Any] = {
        "buffer_size": rl.buffer_size,
        "batch_size": rl.batch_size,
        "tau": rl.tau,
        "gamma": rl.gamma,
        "learning_starts": rl.learning_starts,
        "train_freq": rl.train_freq,
        "gradient_steps": 1,
        "n_steps": rl.n_step_returns,
        "seed": rl.seed,
        "device": "cpu",
        "verbose": 0,
        "tensorboard_log": str(tensorboard_dir) if tensorboard_dir else None,
    }
    agent = _dqn(env, rl, critic, common) if algo == "dqn" else _ddpg(env, rl, critic, common)
    if tensorboard_dir is None:  # SB3 would otherwise make an empty log folder in /tmp
        agent.set_logger(Logger(folder=None, output_formats=[]))
    return agent


def _dqn(env: EcoAccEnv, rl: RlConfig, critic: list[int], common: dict[str, Any]) -> BaseAlgorithm:
    return _Dqn(
        "MlpPolicy",
        env,
        learning_rate=rl.critic_learning_rate,
        target_update_interval=1,  # soft target update every step with tau (paper)
        exploration_fraction=rl.exploration_fraction,
        exploration_final_eps=rl.exploration_final_eps,
        policy_kwargs={"net_arch": critic},
        **common,
    )


def _ddpg(env: EcoAccEnv, rl: RlConfig, critic: list[int], common: dict[str, Any]) -> BaseAlgorithm:
    n_actions = env.action_space.shape[0]
    noise = NormalActionNoise(np.zeros(n_actions), np.full(n_actions, 2.0 * rl.action_noise))
    return _Ddpg(
        "MlpPolicy",
        env,
        actor_lr=rl.actor_learning_rate,
        critic_lr=rl.critic_learning_rate,
        q_weight=rl.actor_q_weight,
        action_noise=noise,
        policy_kwargs={"net_arch": {"pi": [rl.actor_units] * rl.actor_layers, "qf": critic}},
        **common,
    )


@dataclass
class EpisodeLog:
    """Per-episode outcome of a training run."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    cycles: list[str] = field(default_factory=list)
    energy_kWh: list[float] = field(default_factory=list)
    distance_m: list[float] = field(default_factory=list)
    ended_by: list[str] = field(default_factory=list)  # cycle end, collision or gap lost

    def as_dict(self) -> dict[str, list[Any]]:
        return {k: list(v) for k, v in self.__dict__.items()}


class TrainingMonitor(BaseCallback):
    """Counts episodes, logs them, stops after ``episodes`` (or the time limit), checkpoints,
    evaluates the greedy policy and keeps the best one, shows progress. DQN's epsilon
    falls with the episode count (SB3's schedule counts steps, unknown in advance here)."""

    def __init__(
        self,
        config: Config,
        episodes: int,
        checkpoint_dir: Path | None,
        progress: bool,
        evaluator: Any = None,
    ) -> None:
        super().__init__()
        rl = config.rl
        self.episodes, self.checkpoint_every = episodes, rl.checkpoint_episodes
        self.eval_every, self.evaluator = rl.eval_every_episodes, evaluator
        self.deadline = time.monotonic() + 60.0 * rl.max_training_minutes
        self.eps_initial, self.eps_final = rl.exploration_initial_eps, rl.exploration_final_eps
        self.eps_fraction = rl.exploration_fraction
        self.checkpoint_dir = checkpoint_dir
        self.log = EpisodeLog()
        self.evaluations: list[dict[str, Any]] = []
        self.best_score, self.best_state, self.best_episode = -np.inf, None, 0
        self.best_objective = float("nan")
        self.stopped_by = "episodes"
        self.progress = progress
        self._bar: Any = None
        self._ret = self._energy = self._dist = 0.0
        self._len = 0

    def epsilon(self, _progress_remaining: float = 0.0) -> float:
        """DQN exploration rate: initial -> final over the first share of the episodes."""
        done = len(self.log.returns) / max(self.episodes * self.eps_fraction, 1.0)
        return self.eps_initial + min(done, 1.0) * (self.eps_final - self.eps_initial)

    def __getstate__(self) -> dict[str, Any]:
        # SB3 pickles DQN's exploration_schedule (this object's bound method) into its zip;
        # the progress bar holds the terminal stream, which need not be picklable
        return {**self.__dict__, "_bar": None}

    def _on_training_start(self) -> None:
        if self.progress:
            self._bar = progress_bar(
                total=self.episodes, unit="episode", desc="training", leave=True
            )
        if self.evaluator is not None:
            self._evaluate(0)  # the starting policy (a teacher's clone) is a candidate too

    def _on_step(self) -> bool:
        reward = float(self.locals["rewards"][0])
        info = self.locals["infos"][0]
        self._ret += reward
        self._len += 1
        self._energy += info["plant_energy_J"] / 3.6e6
        self._dist += info["distance_m"]
        if not self.locals["dones"][0]:
            return True
        self._end_episode(info)
        if time.monotonic() > self.deadline:
            self.stopped_by = "time limit"
            return False
        return len(self.log.returns) < self.episodes

    def _end_episode(self, info: dict[str, Any]) -> None:
        log = self.log
        log.returns.append(self._ret)
        log.lengths.append(self._len)
        log.cycles.append(info["cycle"])
        log.energy_kWh.append(self._energy)
        log.distance_m.append(self._dist)
        ended = (
            "collision" if info["collision"] else "gap lost" if info["gap_lost"] else "cycle end"
        )
        log.ended_by.append(ended)
        self._ret = self._energy = self._dist = 0.0
        self._len = 0
        n = len(log.returns)
        self.logger.record("episode/return", log.returns[-1])
        self.logger.record(
            "episode/km_per_kwh", _km_per_kwh(log.distance_m[-1], log.energy_kWh[-1])
        )
        if self._bar is not None:
            recent = np.mean(log.returns[-20:])
            self._bar.set_postfix(ret=f"{recent:.0f}", last=ended, refresh=False)
            self._bar.update(1)
        if self.checkpoint_dir is not None and n % self.checkpoint_every == 0:
            self.model.save(self.checkpoint_dir / f"checkpoint_{n:05d}.zip")
        if self.evaluator is not None and n % self.eval_every == 0:
            self._evaluate(n)

    def _evaluate(self, n: int) -> None:
        figures = self.evaluator(self.model)
        self.evaluations.append({"episode": n, **figures})
        self.logger.record("eval/score", figures["score"])
        if figures["score"] > self.best_score:
            self.best_score, self.best_episode = figures["score"], n
            self.best_objective = figures["objective"]
            self.best_state = copy.deepcopy(self.model.policy.state_dict())

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
        if self.evaluator is not None:
            self._evaluate(len(self.log.returns))
            if self.best_state is not None:
                self.model.policy.load_state_dict(self.best_state)


def _km_per_kwh(distance_m: float, energy_kWh: float) -> float:
    return distance_m / 1000.0 / energy_kWh if energy_kWh > 0 else float("nan")


@dataclass(frozen=True)
class TrainingResult:
    """A trained agent (the best evaluated policy) with its logs and the cost of training."""

    agent: BaseAlgorithm
    log: EpisodeLog
    seconds: float
    env_steps: int
    evaluations: list[dict[str, Any]]
    best_episode: int
    stopped_by: str
    pretraining: dict[str, Any] | None = None
    objective: dict[str, float] | None = None  # training objective: DAgger clone and kept

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")


def train_agent(
    algo: str,
    config: Config,
    cycles: tuple[str, ...],
    episodes: int,
    checkpoint_dir: Path | None = None,
    tensorboard_dir: Path | None = None,
    progress: bool = True,
    tables_dir: Path = Path("artifacts") / "dp",
) -> TrainingResult:
    """Train ``algo`` on episodes drawn from ``cycles`` until ``episodes`` have ended,
    starting from the ``[rl] teacher``'s demonstrations (DP tables found or solved in
    ``tables_dir``)."""
    torch.set_num_threads(config.rl.torch_threads)
    torch.manual_seed(config.rl.seed)
    env = EcoAccEnv(config, cycles, action_kind(algo))
    env.reset(seed=config.rl.seed)
    agent = build_agent(algo, env, config, tensorboard_dir)
    if checkpoint_dir is not None:
        checkpoint_dir.mkdir(parents=True, exist_ok=True)
    evaluator = _evaluator(env, config)
    start = time.perf_counter()
    teacher = make_teacher(config, env.models, cycles, tables_dir, progress)
    pretraining = None
    monitor = TrainingMonitor(config, episodes, checkpoint_dir, progress, evaluator)
    if teacher is not None:
        start_from = pretrain(agent, env, teacher.policy, config, progress, evaluator)
        pretraining = {
            **start_from.report,
            "teacher_chain": list(teacher.chain_cycles),
            "teacher_chain_candidates": teacher.candidates,
        }
        # DAgger's clone competes with every evaluation of the RL phase (as episode 0)
        monitor.best_score, monitor.best_state = start_from.clone_score, start_from.clone_state
        monitor.best_objective = start_from.clone_objective
        if config.rl.teacher_loss_weight > 0.0:
            weight = config.rl.teacher_loss_weight
            agent.teacher = TeacherLabels.of(start_from.demonstrations, weight)
    if algo == "dqn":
        agent.exploration_schedule = monitor.epsilon
    # SB3 counts its budget (and DQN's epsilon schedule) in steps; training ends on the
    # episode count, and the budget is what that many full-length episodes take
    sim = config.simulation
    trip_steps = math.ceil(sim.trip_timeout_s / sim.time_step_s) if config.rl.trip_share else 0
    budget = episodes * (max(cycle.speed_mps.size - 1 for cycle in env.cycles) + trip_steps)
    agent.learn(total_timesteps=budget, callback=monitor)
    seconds = time.perf_counter() - start
    objective = None
    if teacher is not None:
        objective = {"dagger_clone": start_from.clone_objective, "kept": monitor.best_objective}
    return TrainingResult(
        agent,
        monitor.log,
        seconds,
        int(agent.num_timesteps),
        monitor.evaluations,
        monitor.best_episode,
        monitor.stopped_by,
        pretraining,
        objective,
    )


def _evaluator(env: EcoAccEnv, config: Config):
    """A candidate's greedy runs (:func:`candidate_figures`): on the ranking cycles and on its
    own training cycles from their start, each in an environment of its own (the training one
    keeps its state). They rank DAgger rounds and checkpoints."""
    names = [c.name for c in env.cycles]
    ranking = ranking_cycles(config, names)
    ranking_env = EcoAccEnv(config, list(ranking), env.action_kind, env.models)
    training_env = EcoAccEnv(config, names, env.action_kind, env.models)
    front = front_km_per_kwh(env.models, config, (*ranking, *names))

    def evaluate(agent: BaseAlgorithm) -> dict[str, Any]:
        ranked = evaluate_greedy(agent, ranking_env, front)
        return candidate_figures(ranked, evaluate_greedy(agent, training_env, front))

    return evaluate
