"""RL: the environment (same dynamics as the simulator, the paper's reward), SB3 training
on tiny runs, the ONNX policies and their use as simulator policies."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
from coarse_config import COARSE, TINY_DAGGER
from gymnasium.utils.env_checker import check_env

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.cycles import load_cycle
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.rl import ENV_ID
from ecoacc_codegen.rl.artifact import kept_policy_warning
from ecoacc_codegen.rl.env import GAP_BONUS, SPLIT_BONUS, EcoAccEnv
from ecoacc_codegen.simulation.policy import NetForce
from ecoacc_codegen.simulation.simulator import simulate

#: A training run of a few short episodes from a coarse DP-II teacher: proves the pipeline,
#: learns nothing.
TINY_RL = {
    "dp": COARSE["dp"],
    "rl": {
        "episodes": 4,
        "learning_starts": 50,
        "buffer_size": 2000,
        "actor_units": 16,
        "critic_units": 16,
        "eval_every_episodes": 2,
        "exploring_starts": 1.0,
        **TINY_DAGGER,
    },
}


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_environment_passes_the_gymnasium_checker(kind, models):
    env = EcoAccEnv(Config(), action_kind=kind, models=models)
    check_env(env, skip_render_check=True)
    made = gym.make(ENV_ID, action_kind=kind)
    obs, info = made.reset(seed=3)
    assert made.observation_space.contains(obs) and info["cycle"] in ("hwfet", "us06", "wltc3b")


def test_reward_is_the_papers_table(models):
    config = Config()
    env = EcoAccEnv(config, ["hwfet"], "continuous", models)
    env.reset(seed=0, options={"exploring_start": False})
    for action in ([0.6, -1.0], [0.6, 0.5], [-0.3, -1.0]):
        _, reward, terminated, _, info = env.step(np.array(action, dtype=np.float32))
        power_W = info["plant_energy_J"] / config.simulation.time_step_s
        split_ok = action[0] * max(action[1], 0.0) <= 0.0
        want = config.rl.reward_scale * (
            -power_W / config.rl.power_unit_W + GAP_BONUS + (SPLIT_BONUS if split_ok else 0.0)
        )
        assert reward == pytest.approx(want, rel=1e-12)
        assert not terminated


def _rewards_standing_still(models, baseline: float) -> list[float]:
    """Rewards of a car that never moves until the front car is lost (terminal)."""
    settings = {"rl": {"reward_baseline": baseline}, "constraints": {"safety_front_decel_mps2": 0}}
    env = EcoAccEnv(config_from_mapping(settings), ["hwfet"], "continuous", models)
    env.reset(seed=0, options={"exploring_start": False})
    rewards, terminated = [], False
    while not terminated:
        _, reward, terminated, _, _ = env.step(np.array([0.0, 1.0], np.float32))
        rewards.append(reward)
    return rewards


def test_a_reward_baseline_shifts_every_return_by_one_constant(models):
    paper, shifted = _rewards_standing_still(models, 0.0), _rewards_standing_still(models, 2.0)
    gamma = Config().rl.gamma
    np.testing.assert_allclose(np.subtract(paper, shifted)[:-1], 2.0)
    discount = gamma ** np.arange(len(paper))
    # the discounted return from the start falls by baseline / (1 - gamma), as for a run that
    # never ends: the terminal step pays what the baselines after it would have given
    gap = float(discount @ np.asarray(paper) - discount @ np.asarray(shifted))
    assert gap == pytest.approx(2.0 / (1.0 - gamma), rel=1e-9)


def test_environment_has_the_simulators_dynamics(models):
    """A constant net force through the env and through simulate(): the same trajectory."""
    config = Config()
    env = EcoAccEnv(config, ["us06"], "discrete", models)
    level = env.decoder.levels_N.index(800.0)
    env.reset(seed=0, options={"exploring_start": False})
    energies = []
    for _ in range(40):
        _, _, terminated, _, info = env.step(level)
        energies.append(info["plant_energy_J"])
        if terminated:
            break

    class Constant:
        name = "constant"

        def reset(self):
            pass

        def act(self, obs):
            return NetForce(800.0)

    run = simulate(Constant(), load_cycle("us06"), models, config)
    np.testing.assert_allclose(energies, run.trajectory["plant_energy_J"][: len(energies)])


def test_collision_and_lost_gap_terminate_and_the_cycle_end_truncates(models):
    # the safety check off: it would keep full throttle off the front car
    config = config_from_mapping({"constraints": {"safety_front_decel_mps2": 0.0}})
    env = EcoAccEnv(config, ["hwfet"], "continuous", models)
    env.reset(seed=0, options={"exploring_start": False})
    for _ in range(400):  # never move: the front car drives away
        _, _, terminated, truncated, info = env.step(np.array([0.0, 1.0], np.float32))
        if terminated:
            break
    assert terminated and info["gap_lost"] and not truncated
    env.reset(seed=0, options={"exploring_start": False})
    for _ in range(400):  # full throttle: runs into the front car
        _, _, terminated, truncated, info = env.step(np.array([1.0, -1.0], np.float32))
        if terminated:
            break
    assert terminated and info["collision"]
    guarded = EcoAccEnv(Config(), ["hwfet"], "continuous", models)
    guarded.reset(seed=0, options={"exploring_start": False})
    for _ in range(400):  # full throttle with the paper's safety check: it brakes in time
        _, _, terminated, truncated, info = guarded.step(np.array([1.0, -1.0], np.float32))
        if terminated:
            break
    assert not info["collision"]
    short = EcoAccEnv(config, ["hwfet"], "discrete", models)
    short.reset(seed=0, options={"exploring_start": False})
    short._k = short._cycle.speed_mps.size - 2  # one step before the end of the cycle
    short._gap = 50.0
    *_, truncated, _ = short.step(short.decoder.levels_N.index(0.0))
    assert truncated


def test_ddpg_actions_decode_to_the_actuator_ranges(models):
    env = EcoAccEnv(Config(), action_kind="continuous", models=models)
    full = env.decoder.decode(np.array([1.0, 1.0]))
    assert full.motor_force_N == pytest.approx(models.controller.fit.force_bar_N)
    assert full.brake_force_N == pytest.approx(models.vehicle.brake_force_max_N)
    released = env.decoder.decode(np.array([-0.5, -0.2]))
    assert released.brake_force_N == 0.0 and released.motor_force_N < 0.0


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["dqn", "ddpg"])
def test_tiny_training_exports_a_validated_onnx_policy(
    tmp_path, capsys, monkeypatch, write_file, algo
):
    config_path = write_file(_toml(TINY_RL))
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where SB3 puts unasked-for logs
    out = tmp_path / "rl"
    status = main(
        [
            "rl",
            "train",
            "--algo",
            algo,
            "--config",
            str(config_path),
            "--out",
            str(out),
            "--tables",
            str(tmp_path / "dp"),
            "--no-progress",
        ]
    )
    captured = capsys.readouterr()
    assert status == 0, captured.err
    (onnx_path,) = out.glob(f"{algo}-hwfet+us06+wltc3b-*.onnx")
    summary = json.loads(onnx_path.with_suffix(".json").read_text())
    assert summary["training"]["episodes"] == 4
    assert summary["onnx_validation"]["observations"] >= 1000
    assert summary["onnx_validation"]["max_abs_error_N"] < 0.05
    if algo == "dqn":
        assert summary["onnx_validation"]["action_mismatches"] == 0
    assert summary["evaluations"][0]["episode"] == 0, "the starting policy is evaluated"
    assert [r["round"] for r in summary["pretraining"]["rounds"]] == [0, 1]
    assert "teacher dp2: 2 DAgger rounds" in captured.out
    assert list((tmp_path / "dp").glob("value_table-*.npz")), "the teacher's table is cached"
    assert (out / f"{onnx_path.stem}_rewards.png").is_file()
    assert not list(scratch.glob("SB3-*")), "training leaves no SB3 log folder in the temp dir"
    model = onnx.load(str(onnx_path))
    ops = {n.op_type for n in model.graph.node}
    assert ops <= {"Gemm", "Relu", "Tanh", "Mul", "Add", "ArgMax", "Gather"}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["algorithm"] == algo and json.loads(meta["train_cycles"])
    # the trained model is found by its settings and drives a cycle as a simulator policy
    config = config_from_mapping(TINY_RL)
    from ecoacc_codegen.policies import PolicyContext, make_policy

    context = PolicyContext(
        build_models(config), config, load_cycle("hwfet"), artifacts_dir=tmp_path, progress=False
    )
    policy = make_policy(algo, context)
    run = simulate(policy, load_cycle("hwfet"), context.models, config)
    assert np.isfinite(run.metrics["energy_kWh"])


def _toml(mapping: dict) -> str:
    return "".join(
        f"[{section}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
        for section, keys in mapping.items()
    )


def test_rl_train_rejects_bad_arguments(capsys):
    assert main(["rl", "train", "--algo", "ppo"]) == 2
    assert "unknown algorithm 'ppo'" in capsys.readouterr().err
    assert main(["rl", "train", "--algo", "dqn", "--episodes", "0"]) == 2
    assert "--episodes must be > 0" in capsys.readouterr().err


def test_trained_model_path_is_keyed_by_its_settings(tmp_path):
    from ecoacc_codegen.rl.artifact import model_stem

    a = model_stem("dqn", ("hwfet", "us06"), Config())
    b = model_stem("dqn", ("hwfet", "us06"), config_from_mapping({"rl": {"gamma": 0.95}}))
    c = model_stem("dqn", ("hwfet", "us06"), config_from_mapping({"rl": {"torch_threads": 2}}))
    assert a != b and a == c and a.startswith("dqn-hwfet+us06-")
    assert Path(a).name == a


def test_leave_one_out_and_per_cycle_on_the_command_line_apply_to_rl_models():
    import argparse

    from ecoacc_codegen.cli.dp_cmd import config_with_training

    args = argparse.Namespace(config=None, train_cycles=None, leave_one_out=True, per_cycle=False)
    config = config_with_training(args)
    assert config.dp.training == config.rl.training == "leave-one-out"
    args.leave_one_out, args.per_cycle = False, True
    config = config_with_training(args)
    assert config.dp.training == config.rl.training == "per-cycle"
    args.per_cycle = False
    assert config_with_training(args).rl.training == "all"
    args.leave_one_out = args.per_cycle = True
    with pytest.raises(EcoAccError, match="exclude each other"):
        config_with_training(args)


def test_a_kept_policy_below_the_front_car_or_unfinished_is_named_in_one_line():
    def evaluation(episode, score, ended):
        return {
            "episode": episode,
            "score": score,
            "cycles": [{"cycle": "nedc", "ended_by": ended}],
        }

    good, poor = evaluation(0, 1.02, "trip done"), evaluation(100, 0.82, "trip done")
    crashed = evaluation(25, -0.02, "collision")
    assert kept_policy_warning("ddpg-x", 0, [good, poor]) is None
    assert "at 0.82 of the front car's km/kWh" in kept_policy_warning("ddpg-x", 100, [good, poor])
    assert "trip of nedc (inside the smallest gap)" in kept_policy_warning(
        "ddpg-x", 25, [crashed, poor]
    )
