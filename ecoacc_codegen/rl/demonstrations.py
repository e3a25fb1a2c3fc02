"""Teacher demonstrations for the RL agents: DAgger, then a critic warm-up.

Not in the paper: trained from scratch, neither agent got near the paper's
figures here (README, section Reinforcement learning). With ``[rl] teacher``
set, training starts from a DP-Forward controller's demonstrations:

1. **DAgger** (Ross, Gordon, Bagnell 2011): the teacher drives the training
   cycles (from their start and from exploring starts); the agent's policy is
   fitted to the teacher's actions at every visited state (DDPG's actor by mean
   squared error, DQN's Q-network as a classifier); then the *agent* drives and
   the teacher labels the states the agent reaches, the data are pooled and the
   policy refitted, ``dagger_rounds`` times. The teacher's commands are mapped
   into the agent's action space (nearest net-force level for DQN).
2. **Critic warm-up**: every driven transition, with the paper's reward, goes
   into SB3's replay buffer; the critic (DDPG) or Q-network (DQN) is fitted to
   it with SB3's own TD update before the agent's policy learns from it, so
   reinforcement learning starts from values that match the teacher-like policy
   (DQN adds DQfD's large-margin loss, Hester et al. 2018, so that its argmax
   stays the teacher's action where it was labelled).

3. **RL phase**: SB3's ``learn`` goes on from there with the paper's reward,
   and after each of its updates the agent takes one step on the teacher's
   labels (:class:`TeacherLabels`, ``teacher_loss_weight``). The training
   monitor keeps the best greedy evaluation, the DAgger clone (episode 0)
   included: in the measured runs the RL phase beat it by little or not at all (README).

The teacher is built from the training cycles only (its DP table's Markov chain
too), so the honest protocol stays honest. With ``[rl] teacher_chain = "best"`` a
per-cycle agent's teacher may instead use the chain of the whole training pool
(``[rl] train_cycles``), if that one ranks better (``simulation/validation.py``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import Logger

from ..config import Config
from ..dp.policies import FORWARD_POLICIES
from ..dp.table import ensure_value_table
from ..model import Models
from ..model.expressions import NUMPY, mean_speed_step
from ..progress import progress_bar
from ..simulation.policy import IdmPolicy, Policy, to_motor_brake
from ..simulation.validation import validation_score
from .env import ContinuousActions, DiscreteActions, EcoAccEnv

#: DDPG's brake target where the teacher does not brake: inside the dead band of
#: ``F_b = max(a1, 0) F_b,max``, so that a small fitting error does not brake.
BRAKE_OFF_TARGET = -0.25
#: DDPG's brake label where the teacher stops the car within the step (or holds it at rest):
#: this share of F_b,max (1200 N). Stopping otherwise differs from creeping by ~0.05 in a0
#: (-166 N against the rolling resistance's +138 N), below the clone's fitting error: a clone
#: crept at 0.19 m/s into the parked front car at the trip's end.
STANDSTILL_BRAKE_TARGET = 0.1
#: Batch of the behaviour-cloning fit.
BC_BATCH = 256
#: Critic warm-up: the target networks follow the critic every so many updates.
WARMUP_TARGET_EVERY = 250
#: DQfD's margin: the labelled action's Q must beat every other by this (reward units).
DQFD_MARGIN = 0.8


@dataclass(frozen=True)
class Teacher:
    """A teacher policy and the cycles its DP table's chain was fitted to (IDM: none)."""

    policy: Policy
    chain_cycles: tuple[str, ...]
    candidates: dict[str, float]  # chain cycles -> ranking score (validation_score)


def teacher_chain_candidates(
    config: Config, train_cycles: tuple[str, ...]
) -> list[tuple[str, ...]]:
    """The chains a teacher may be built on: the agent's own training cycles and, for a
    per-cycle agent with ``teacher_chain = "best"``, the whole pool (never a held-out cycle)."""
    rl = config.rl
    own = tuple(train_cycles)
    pool = tuple(rl.train_cycles)
    if rl.teacher_chain == "own" or rl.training != "per-cycle" or set(pool) == set(own):
        return [own]
    return [own, pool]


def make_teacher(
    config: Config, models: Models, train_cycles: tuple[str, ...], tables_dir: Path, progress: bool
) -> Teacher | None:
    """The configured teacher (``None``: none): IDM, or a DP controller on a table of the
    training cycles or of the candidate chain whose teacher ranks best
    (:func:`validation_score`)."""
    name = config.rl.teacher
    if name == "none":
        return None
    if name == "idm":  # no table: the chain is none of the cycles
        idm = IdmPolicy(config.idm, models, config.simulation.time_step_s)
        return Teacher(idm, (), {})

    candidates = teacher_chain_candidates(config, train_cycles)
    policies, scores = [], {}
    for chain in candidates:
        table = ensure_value_table(config, models, chain, tables_dir, progress=progress)
        policy = FORWARD_POLICIES[name](table, models, config)
        policies.append(policy)
        if len(candidates) > 1:
            figures = validation_score(lambda p=policy: p, models, config, train_cycles)
            scores["+".join(chain)] = figures["score"]
    best = int(np.argmax(list(scores.values()))) if scores else 0
    return Teacher(policies[best], candidates[best], scores)


def teacher_label(env: EcoAccEnv, teacher: Policy) -> np.ndarray | int:
    """The teacher's command at the environment's state, in the agent's action space.

    Called once per step of every run (the teacher keeps the front speed's history).
    """
    command = teacher.act(env.measurement())
    dt = env.config.simulation.time_step_s
    motor, brake = to_motor_brake(env.models, command, env.speed_mps, dt)
    decoder = env.decoder
    if isinstance(decoder, DiscreteActions):
        return int(np.argmin(np.abs(np.asarray(decoder.levels_N) - (motor - brake))))
    assert isinstance(decoder, ContinuousActions)
    a_brake = brake / decoder.brake_force_max_N if brake > 0.0 else BRAKE_OFF_TARGET
    veh = env.models.vehicle
    if mean_speed_step(env.speed_mps, motor - brake, veh, dt, NUMPY) <= 0.0:  # at rest next
        a_brake = max(a_brake, STANDSTILL_BRAKE_TARGET)
    a_motor = np.clip(motor / decoder.motor_force_scale_N, -1.0, 1.0)
    return np.array([a_motor, a_brake], dtype=np.float32)


@dataclass
class Demonstrations:
    """Labelled states (for the policy fit) and driven transitions (for the replay buffer)."""

    observations: list[np.ndarray] = field(default_factory=list)
    labels: list[Any] = field(default_factory=list)
    transitions: list[tuple[Any, ...]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.labels)


def drive(
    env: EcoAccEnv,
    teacher: Policy,
    agent: BaseAlgorithm | None,
    cycle: str,
    exploring_start: bool,
    demos: Demonstrations,
    trip: bool | None = None,
) -> None:
    """One run: the agent drives (the teacher where ``agent`` is None), the teacher labels.

    ``trip``: the run goes on after the cycle (None: drawn as the environment's episodes)."""
    options = {"cycle": cycle, "exploring_start": exploring_start, "trip": trip}
    obs, _ = env.reset(options=options)
    teacher.reset()
    while True:
        label = teacher_label(env, teacher)
        action = label if agent is None else agent.predict(obs, deterministic=True)[0]
        next_obs, reward, terminated, truncated, info = env.step(action)
        demos.observations.append(obs)
        demos.labels.append(label)
        demos.transitions.append((obs, next_obs, action, reward, terminated, truncated, info))
        obs = next_obs
        if terminated or truncated:
            return


def has_actor(agent: BaseAlgorithm) -> bool:
    """DDPG (an actor beside the critic) rather than DQN (the Q-network is the policy)."""
    return hasattr(agent, "actor")


def policy_network(agent: BaseAlgorithm) -> torch.nn.Module:
    """The network whose output is the agent's action (DDPG's actor, DQN's Q-network)."""
    return agent.actor if has_actor(agent) else agent.q_net


def behaviour_clone(agent: BaseAlgorithm, demos: Demonstrations, epochs: int, lr: float) -> float:
    """Fit the agent's policy to the teacher's labels; returns the last epoch's mean loss."""
    net = policy_network(agent)
    data = TeacherLabels.of(demos, weight=1.0)
    x, y = data.observations, data.labels
    discrete = not has_actor(agent)
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    loss_sum = 0.0
    for _ in range(epochs):
        loss_sum, order = 0.0, torch.randperm(len(x))
        for start in range(0, len(x), BC_BATCH):
            batch = order[start : start + BC_BATCH]
            out = net(x[batch])
            loss = F.cross_entropy(out, y[batch]) if discrete else F.mse_loss(out, y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_sum += float(loss.detach()) * len(batch)
    return loss_sum / len(x)


def fill_replay_buffer(agent: BaseAlgorithm, demos: Demonstrations) -> None:
    """Every driven transition into SB3's buffer, as its own collection would add it."""
    buffer = agent.replay_buffer
    for obs, next_obs, action, reward, terminated, truncated, info in demos.transitions:
        done = terminated or truncated
        info = {**info, "TimeLimit.truncated": truncated and not terminated}
        buffer.add(
            obs[None],
            next_obs[None],
            np.asarray(action).reshape(1, -1),
            np.array([reward]),
            np.array([done]),
            [info],
        )


def warm_up_critic(agent: BaseAlgorithm, demos: Demonstrations, steps: int) -> None:
    """Fit the critic / Q-network to the buffer with SB3's TD update, the policy held."""
    if steps <= 0:
        return
    if has_actor(agent):
        _warm_up_ddpg(agent, steps)
    else:
        _warm_up_dqn(agent, demos, steps)


def _warm_up_ddpg(agent: Any, steps: int) -> None:
    # SB3's TD3/DDPG update with the actor update delayed past the warm-up; the target
    # critic follows the critic every WARMUP_TARGET_EVERY updates (fitted Q iteration)
    delay, agent.policy_delay = agent.policy_delay, steps + 1
    if not hasattr(agent, "_logger"):  # SB3's train() logs; learn() sets the real logger later
        agent._logger = Logger(folder=None, output_formats=[])
    agent.actor_target.load_state_dict(agent.actor.state_dict())
    n_updates = agent._n_updates
    try:
        for done in range(0, steps, WARMUP_TARGET_EVERY):
            agent.train(gradient_steps=min(WARMUP_TARGET_EVERY, steps - done), batch_size=256)
            agent.critic_target.load_state_dict(agent.critic.state_dict())
    finally:
        agent.policy_delay, agent._n_updates = delay, n_updates


def large_margin_loss(q_net: torch.nn.Module, obs: torch.Tensor, labels: torch.Tensor) -> Any:
    """DQfD's ``max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)``, ``l`` = the margin off the label."""
    q_all = q_net(obs)
    margin = torch.full_like(q_all, DQFD_MARGIN).scatter(1, labels[:, None], 0.0)
    q_label = q_all.gather(1, labels[:, None])
    return ((q_all + margin).max(dim=1, keepdim=True).values - q_label).mean()


def _warm_up_dqn(agent: Any, demos: Demonstrations, steps: int) -> None:
    """DQfD's pre-training: SB3's TD loss (n-step, as its buffer samples) plus the margin."""
    labels = TeacherLabels.of(demos, weight=1.0)
    q_net, target = agent.q_net, agent.q_net_target
    optimizer = agent.policy.optimizer
    for step in range(steps):
        data = agent.replay_buffer.sample(agent.batch_size)
        discounts = data.discounts if data.discounts is not None else agent.gamma
        with torch.no_grad():
            next_q = target(data.next_observations).max(dim=1, keepdim=True).values
            td_target = data.rewards + (1 - data.dones) * discounts * next_q
        q = q_net(data.observations).gather(1, data.actions.long())
        obs, label = labels.sample(agent.batch_size)
        loss = F.smooth_l1_loss(q, td_target) + large_margin_loss(q_net, obs, label)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(q_net.parameters(), agent.max_grad_norm)
        optimizer.step()
        if (step + 1) % WARMUP_TARGET_EVERY == 0:
            target.load_state_dict(q_net.state_dict())
    target.load_state_dict(q_net.state_dict())


@dataclass
class TeacherLabels:
    """The teacher's labels kept for the RL phase: after each of SB3's updates the agent
    takes one step on them (DQN: DQfD's margin loss; DDPG: the actor's squared error to the
    teacher's action), weighted by ``[rl] teacher_loss_weight``."""

    observations: torch.Tensor
    labels: torch.Tensor
    weight: float

    @classmethod
    def of(cls, demos: Demonstrations, weight: float) -> TeacherLabels:
        labels = np.array(demos.labels)
        dtype = torch.long if labels.ndim == 1 else torch.float32
        obs = torch.as_tensor(np.array(demos.observations))
        return cls(obs, torch.as_tensor(labels, dtype=dtype), weight)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        index = torch.randint(len(self.labels), (batch_size,))
        return self.observations[index], self.labels[index]

    def step(self, agent: Any, batch_size: int) -> float:
        obs, label = self.sample(batch_size)
        if has_actor(agent):
            net, optimizer = agent.actor, agent.actor.optimizer
            loss = self.weight * F.mse_loss(net(obs), label)
        else:
            net, optimizer = agent.q_net, agent.policy.optimizer
            loss = self.weight * large_margin_loss(net, obs, label)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return float(loss.detach())


@dataclass
class Pretraining:
    """What DAgger left: its report, the clone (SB3 policy state) with its greedy score, and
    the pooled demonstrations."""

    report: dict[str, Any]
    clone_state: dict[str, Any]
    clone_score: float
    demonstrations: Demonstrations
    clone_objective: float = float("nan")  # the kept round's training objective


def kept_round(scores: list[float]) -> int:
    """The DAgger round to keep, from each round's greedy score (``evaluation.score``: above
    0 only where every training trip was done).

    DAgger returns its best iterate, and round 0's fit (the teacher's own states only, when
    later rounds follow) is not a candidate: scored on the training cycles it drove, it
    generalised worst (beyond 2000 m on an unseen cycle). Unless no later round completed
    its training trips: then round 0 is kept if it scored higher (a later round that
    collides on every trip was kept over a round 0 that completed them all)."""
    later = range(1, len(scores)) if len(scores) > 1 else range(len(scores))
    best = max(later, key=lambda k: (scores[k], -k))
    if scores[best] <= 0.0 and scores[0] > scores[best]:
        return 0
    return best


def pretrain(
    agent: BaseAlgorithm,
    env: EcoAccEnv,
    teacher: Policy,
    config: Config,
    progress: bool = True,
    evaluate: Any = None,
) -> Pretraining:
    """DAgger rounds, the buffer filled, the critic warmed up."""
    rl = config.rl
    demos = Demonstrations()
    rounds: list[dict[str, Any]] = []
    bar = progress_bar(
        total=rl.dagger_rounds + 1, desc="DAgger", unit="round", disable=not progress
    )
    scores: list[float] = []
    states: list[dict[str, Any]] = []
    for round_index in range(rl.dagger_rounds + 1):
        driver = None if round_index == 0 else agent  # round 0: the teacher drives
        for cycle in env.cycles:
            # from the start, to the end of the trip: the whole cycle and the stop behind it
            drive(env, teacher, driver, cycle.name, False, demos, trip=True)
            for _ in range(rl.dagger_exploring_starts):
                drive(env, teacher, driver, cycle.name, True, demos)
        loss = behaviour_clone(agent, demos, rl.bc_epochs, rl.bc_learning_rate)
        report = {"round": round_index, "labelled_states": len(demos), "bc_loss": loss}
        if evaluate is not None:
            report["greedy"] = evaluate(agent)
            scores.append(report["greedy"]["score"])
            states.append(copy.deepcopy(agent.policy.state_dict()))
        rounds.append(report)
        bar.update(1)
    bar.close()
    best_round, best_score, objective = None, -np.inf, float("nan")
    if scores:
        best_round = kept_round(scores)
        best_score = scores[best_round]
        objective = rounds[best_round]["greedy"].get("objective", objective)
        agent.policy.load_state_dict(states[best_round])
    clone = copy.deepcopy(agent.policy.state_dict())
    fill_replay_buffer(agent, demos)
    policy_state = copy.deepcopy(policy_network(agent).state_dict())
    warm_up_critic(agent, demos, rl.critic_warmup_steps)
    if has_actor(agent):  # the warm-up trains the critic only: the actor is as cloned
        agent.actor.load_state_dict(policy_state)
        agent.actor_target.load_state_dict(policy_state)
    summary = {
        "teacher": rl.teacher,
        "rounds": rounds,
        "transitions": len(demos.transitions),
        "best_round": best_round,
    }
    return Pretraining(summary, clone, float(best_score), demos, objective)
