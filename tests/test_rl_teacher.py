"""RL teacher demonstrations: labels in the agent's action space, DAgger's pooled runs, the
replay buffer and the critic warm-up (IDM stands in for the DP teacher: no table to solve)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.cycles import load_cycle, select_training_cycles
from ecoacc_codegen.model import build_models
from ecoacc_codegen.rl.agents import build_agent
from ecoacc_codegen.rl.artifact import model_stem
from ecoacc_codegen.rl.demonstrations import (
    BRAKE_OFF_TARGET,
    STANDSTILL_BRAKE_TARGET,
    Demonstrations,
    TeacherLabels,
    drive,
    kept_round,
    make_teacher,
    pretrain,
    teacher_chain_candidates,
    teacher_label,
)
from ecoacc_codegen.rl.env import EcoAccEnv
from ecoacc_codegen.rl.evaluation import (
    CycleEvaluation,
    candidate_figures,
    evaluate_greedy,
    front_km_per_kwh,
    score,
    training_objective,
)
from ecoacc_codegen.simulation.policy import IdmPolicy, MotorBrake, NetForce
from ecoacc_codegen.simulation.simulator import simulate
from ecoacc_codegen.sweep import teacher_tables

#: Small networks and one DAgger round on one cycle: seconds, not minutes.
SMALL = {
    "critic_units": 32,
    "actor_units": 32,
    "learning_starts": 50,
    "dagger_rounds": 1,
    "dagger_exploring_starts": 0,
    "bc_epochs": 300,
    "critic_warmup_steps": 300,
}


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


class Fixed:
    """A teacher that always answers one command."""

    name = "fixed"

    def __init__(self, command):
        self.command = command

    def reset(self):
        pass

    def act(self, obs):
        return self.command


def test_teacher_commands_become_actions_of_the_agent(models):
    discrete = EcoAccEnv(Config(), ["hwfet"], "discrete", models)
    discrete.reset(seed=0, options={"exploring_start": False})
    levels = discrete.decoder.levels_N
    assert levels[teacher_label(discrete, Fixed(NetForce(1100.0)))] == 1200.0
    assert levels[teacher_label(discrete, Fixed(NetForce(-250.0)))] == -200.0
    continuous = EcoAccEnv(Config(), ["hwfet"], "continuous", models)
    continuous.reset(seed=0, options={"exploring_start": False})
    scale = continuous.decoder.motor_force_scale_N
    brake_max = continuous.decoder.brake_force_max_N
    label = teacher_label(continuous, Fixed(MotorBrake(0.25 * scale, 0.0)))
    np.testing.assert_allclose(label, [0.25, BRAKE_OFF_TARGET], rtol=1e-6)
    assert continuous.decoder.decode(label).brake_force_N == 0.0  # inside the dead band
    label = teacher_label(continuous, Fixed(MotorBrake(-0.1 * scale, 0.5 * brake_max)))
    np.testing.assert_allclose(label, [-0.1, 0.5], rtol=1e-6)
    # a stopped car that the teacher does not drive off is held by the brake
    continuous._speed = 0.0
    label = teacher_label(continuous, Fixed(MotorBrake(0.0, 0.0)))
    np.testing.assert_allclose(label, [0.0, STANDSTILL_BRAKE_TARGET])
    assert continuous.decoder.decode(label).brake_force_N > 0.0
    label = teacher_label(continuous, Fixed(MotorBrake(0.25 * scale, 0.0)))  # drives off
    np.testing.assert_allclose(label, [0.25, BRAKE_OFF_TARGET], rtol=1e-6)
    continuous._speed = 0.19  # creeping; the teacher stops within the step, the label brakes
    assert teacher_label(continuous, Fixed(NetForce(-166.0)))[1] == STANDSTILL_BRAKE_TARGET
    assert teacher_label(continuous, Fixed(NetForce(138.0)))[1] == BRAKE_OFF_TARGET  # creeps on


def _idm_drives_hwfet(models, trip: bool):
    """IDM drives HWFET from its start as the teacher: the env, the teacher and the run."""
    config = Config()
    env = EcoAccEnv(config, ["hwfet"], "discrete", models)
    teacher = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    demos = Demonstrations()
    drive(env, teacher, None, "hwfet", False, demos, trip=trip)
    return env, teacher, demos


def test_a_run_labels_every_state_it_visits(models):
    env, _, demos = _idm_drives_hwfet(models, trip=False)
    steps = len(demos.transitions)
    assert len(demos) == steps == env._cycle.speed_mps.size - 1  # IDM follows to the end
    *_, terminated, truncated, _ = demos.transitions[-1]
    assert truncated and not terminated
    # the teacher drove: each executed action is its label
    assert all(t[2] == label for t, label in zip(demos.transitions, demos.labels, strict=True))


def test_a_trip_run_goes_on_until_the_host_parks_behind_the_front_car(models):
    env, teacher, demos = _idm_drives_hwfet(models, trip=True)
    config = env.config
    cycle_steps = env._cycle.speed_mps.size - 1
    assert env.trip and len(demos) > cycle_steps  # IDM trails the front car at the cycle's end
    *_, terminated, truncated, _ = demos.transitions[-1]
    assert truncated and not terminated  # parked: bootstrapped, not a terminal state
    assert env.speed_mps == 0.0
    assert 0.0 < env.measurement().gap_m <= config.simulation.trip_stop_gap_m
    assert env.measurement().front_speed_mps == 0.0  # the front car stays parked
    # the same run as the simulator's trip protocol: as many steps
    run = simulate(teacher, load_cycle("hwfet"), models, config, "trip")
    assert run.metrics["trip_completed"] and run.trajectory["time_s"].size - 1 == len(demos)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_pretraining_clones_the_teacher_and_warms_the_critic(models, kind):
    torch.manual_seed(0)
    # the safety check off: the clone is judged on the teacher's own states
    config = config_from_mapping({"rl": SMALL, "constraints": {"safety_front_decel_mps2": 0.0}})
    env = EcoAccEnv(config, ["hwfet"], kind, models)
    env.reset(seed=0)
    agent = build_agent("dqn" if kind == "discrete" else "ddpg", env, config)
    teacher = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    result = pretrain(agent, env, teacher, config, progress=False)
    rounds, demos = result.report["rounds"], result.demonstrations
    assert [r["round"] for r in rounds] == [0, 1]
    assert rounds[1]["labelled_states"] > rounds[0]["labelled_states"]  # the agent's run pooled
    assert agent.replay_buffer.size() == result.report["transitions"] == len(demos)
    assert result.clone_score == -np.inf  # no evaluator given
    # after the critic's warm-up the agent still acts as its teacher on the labelled states
    labels = np.array(demos.labels)
    actions = np.array([agent.predict(o, deterministic=True)[0] for o in demos.observations])
    if kind == "discrete":  # DQfD's margin keeps the argmax at the teacher's level
        assert np.mean(actions == labels) > 0.6
    else:
        assert np.mean(np.abs(actions[:, 0] - labels[:, 0])) < 0.05


def _pretrained_ddpg(models, **rl):
    """A small DDPG after DAgger and the critic's warm-up (``rl``: ``[rl]`` overrides), with
    the teacher's labels attached as the RL phase starts."""
    torch.manual_seed(0)
    config = config_from_mapping({"rl": {**SMALL, "dagger_rounds": 0, "bc_epochs": 5, **rl}})
    env = EcoAccEnv(config, ["hwfet"], "continuous", models)
    env.reset(seed=0)
    agent = build_agent("ddpg", env, config)
    teacher = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    start = pretrain(agent, env, teacher, config, progress=False)
    agent.teacher = TeacherLabels.of(start.demonstrations, weight=1.0)
    return agent


def test_the_critic_warm_up_trains_the_critic_only(models):
    cold = _pretrained_ddpg(models, critic_warmup_steps=0)
    warm = _pretrained_ddpg(models, critic_warmup_steps=300)
    for name, value in warm.actor.state_dict().items():  # the clone, untouched
        torch.testing.assert_close(value, cold.actor.state_dict()[name])
        torch.testing.assert_close(warm.actor_target.state_dict()[name], value)
    critic = cold.critic.state_dict()
    assert all(not torch.equal(v, critic[k]) for k, v in warm.critic.state_dict().items())


def test_a_dp_teacher_keys_the_model_by_its_dp_settings():
    coarse = {"dp": {"gap_step_m": 40.0}}
    assert model_stem("dqn", ("hwfet",), Config()) != model_stem(
        "dqn", ("hwfet",), config_from_mapping(coarse)
    )
    # the teacher's table is fitted to the agent's training cycles, whatever [dp] trains on
    honest_dp = {"dp": {"training": "leave-one-out", "train_cycles": ["us06", "wltc3b"]}}
    assert model_stem("dqn", ("hwfet",), Config()) == model_stem(
        "dqn", ("hwfet",), config_from_mapping(honest_dp)
    )
    scratch = {"rl": {"teacher": "none"}}
    assert model_stem("dqn", ("hwfet",), config_from_mapping(scratch)) == model_stem(
        "dqn", ("hwfet",), config_from_mapping({**scratch, **coarse})
    )


def test_an_idm_teacher_needs_no_table_and_keys_the_model_by_its_idm_settings(models):
    idm = config_from_mapping({"rl": {"teacher": "idm"}})
    teacher = make_teacher(idm, models, ("hwfet",), Path("/nonexistent"), progress=False)
    assert isinstance(teacher.policy, IdmPolicy) and teacher.chain_cycles == ()
    assert teacher_tables(idm, ("hwfet",)) == []
    stem = model_stem("dqn", ("hwfet",), idm)
    assert stem == model_stem(
        "dqn",
        ("hwfet",),
        config_from_mapping({"rl": {"teacher": "idm"}, "dp": {"gap_step_m": 40.0}}),
    )
    assert stem != model_stem(
        "dqn",
        ("hwfet",),
        config_from_mapping({"rl": {"teacher": "idm"}, "idm": {"desired_speed_mps": 30.0}}),
    )


def test_only_a_per_cycle_agent_may_take_the_pools_chain():
    pool = ("hwfet", "us06", "wltc3b")

    def candidates(training: str, chain: str, own: tuple[str, ...]):
        config = config_from_mapping({"rl": {"training": training, "teacher_chain": chain}})
        return teacher_chain_candidates(config, own)

    assert candidates("per-cycle", "best", ("us06",)) == [("us06",), pool]
    assert candidates("per-cycle", "own", ("us06",)) == [("us06",)]
    # the honest protocol's teacher never sees the held-out cycle
    assert candidates("leave-one-out", "best", ("hwfet", "us06")) == [("hwfet", "us06")]
    assert candidates("all", "best", pool) == [pool]
    # a per-cycle model and a model of the same cycle under 'all' have different teachers
    per_cycle = config_from_mapping({"rl": {"training": "per-cycle"}})
    assert model_stem("dqn", ("us06",), per_cycle) != model_stem("dqn", ("us06",), Config())


def test_per_cycle_training_is_the_evaluated_cycle_alone():
    pool = ("hwfet", "us06", "wltc3b")
    assert select_training_cycles(pool, "per-cycle", "us06") == ("us06",)
    assert select_training_cycles(pool, "per-cycle", "my.csv") == ("my.csv",)
    assert select_training_cycles(pool, "leave-one-out", "us06") == ("hwfet", "wltc3b")
    assert select_training_cycles(pool, "all", "us06") == pool


def test_dagger_keeps_its_best_evaluated_round_after_the_first(models):
    torch.manual_seed(0)
    config = config_from_mapping({"rl": {**SMALL, "dagger_rounds": 2, "critic_warmup_steps": 0}})
    env = EcoAccEnv(config, ["hwfet"], "continuous", models)
    env.reset(seed=0)
    agent = build_agent("ddpg", env, config)
    teacher = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    seen = []

    def evaluate(evaluated):  # round 0 (the teacher's states only) is no candidate; 2 beats 1
        seen.append({k: v.clone() for k, v in evaluated.policy.state_dict().items()})
        return {"score": [1.5, 0.9, 1.1][len(seen) - 1]}

    result = pretrain(agent, env, teacher, config, progress=False, evaluate=evaluate)
    assert result.report["best_round"] == 2 and result.clone_score == 1.1
    actor = [k for k in seen[0] if k.startswith("actor.")]  # the policy the rounds fitted
    final = agent.policy.state_dict()
    assert actor and all(torch.equal(final[k], seen[2][k]) for k in actor)
    assert not all(torch.equal(seen[1][k], seen[2][k]) for k in actor)


class _GreedyTeacher:
    """An 'agent' whose greedy action is a policy's command mapped to the env's levels."""

    def __init__(self, env: EcoAccEnv, policy) -> None:
        self.env, self.policy = env, policy

    def predict(self, obs, deterministic=True):
        return teacher_label(self.env, self.policy), None


def test_the_greedy_evaluation_drives_to_the_trips_end(models):
    # the safety check off: it would keep the flat-out policy below off the front car
    config = config_from_mapping({"constraints": {"safety_front_decel_mps2": 0.0}})
    env = EcoAccEnv(config, ["hwfet"], "discrete", models)
    front = front_km_per_kwh(models, config, ("hwfet",))
    idm = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    (run,) = evaluate_greedy(_GreedyTeacher(env, idm), env, front)
    assert run.ended_by == "trip done" and run.completed_share == 1.0
    assert 0.97 < run.ratio_to_front < 1.05 and 0.97 < run.trip_ratio_to_front < 1.05
    assert score([run]) == pytest.approx(0.5 * (run.ratio_to_front + run.trip_ratio_to_front))
    flat_out = Fixed(NetForce(max(config.rl.dqn_force_levels_N)))  # drives into the front car
    (crash,) = evaluate_greedy(_GreedyTeacher(env, flat_out), env, front)
    assert crash.ended_by == "collision" and crash.ratio_to_front is None
    assert score([crash]) < 0.0 < score([run])


def test_dagger_keeps_the_best_later_round_unless_none_completed_its_trips():
    assert kept_round([1.20, 1.10, 1.15]) == 2  # round 0 is no candidate while others complete
    assert kept_round([1.20, 1.15, 1.15]) == 1  # ties: the earlier round
    # the DDPG seed 3 of the RL seed study: rounds 1-4 collided on every trip, round 0 did not
    assert kept_round([1.1748, -0.2407, -0.2801, 0.0, 0.0]) == 0
    assert kept_round([-0.5, -0.2, -0.3]) == 1  # nothing completed: the best later round
    assert kept_round([0.9]) == 0  # no later rounds


def _actor_after_one_step(agent, observations, critic_scale: float):
    agent = copy.deepcopy(agent)
    last = [m for m in agent.critic.qf0 if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(critic_scale)
        last.bias.mul_(critic_scale)
    # plain SGD: the step is the gradient (Adam's first step is its sign, scale-free anyway)
    agent.actor.optimizer = torch.optim.SGD(agent.actor.parameters(), lr=0.01)
    torch.manual_seed(1)
    agent._actor_step(observations, 64)
    return agent.actor.state_dict()


def test_td3bc_moves_the_actor_the_same_whatever_the_critics_scale(models):
    agent = _pretrained_ddpg(models, actor_q_weight=2.5)
    before = copy.deepcopy(agent.actor.state_dict())
    batch = agent.replay_buffer.sample(64).observations
    small = _actor_after_one_step(agent, batch, 1.0)
    large = _actor_after_one_step(agent, batch, 1000.0)
    assert any(not torch.equal(small[k], before[k]) for k in before)
    for name, value in small.items():
        torch.testing.assert_close(large[name], value, rtol=1e-4, atol=1e-6)


def test_td3bc_takes_the_teachers_labels_inside_the_actor_step(models, monkeypatch):
    steps = []
    monkeypatch.setattr(TeacherLabels, "step", lambda self, agent, n: steps.append(n))
    _pretrained_ddpg(models, actor_q_weight=2.5).train(gradient_steps=3, batch_size=32)
    assert steps == []  # no separate steps: the labels are in the actor's loss
    _pretrained_ddpg(models, actor_q_weight=0.0).train(gradient_steps=3, batch_size=32)
    assert steps == [32, 32, 32]  # SB3's update, then one step on the labels each


def _run(cycle: str, ended_by: str = "trip done", ratio: float = 1.1, return_: float = 100.0):
    done = ended_by == "trip done"
    share = 1.0 if done else 0.5
    value = ratio if done else None
    return CycleEvaluation(cycle, share, ended_by, value, value, value, return_)


def test_a_candidate_that_fails_a_training_trip_ranks_below_every_complete_one():
    ranking = [_run("udds", ratio=1.3), _run("reversed:hwfet", ratio=1.3)]
    clean = candidate_figures([_run("udds"), _run("reversed:hwfet")], [_run("hwfet")])
    failing = candidate_figures(ranking, [_run("hwfet", "gap lost", return_=50.0)])
    assert clean["score"] == pytest.approx(1.1) and clean["return"] == 100.0
    assert failing["score"] < 0.0 < clean["score"]  # its better ranking runs do not count
    assert failing["return"] == 50.0
    # the training objective: the energy figures of the training trips, as recorded
    assert clean["objective"] == pytest.approx(1.1) == training_objective(clean)
    assert failing["objective"] == pytest.approx(-0.5) == training_objective(failing)
    assert training_objective({"score": 1.0}) is None  # a report from before the measurement
