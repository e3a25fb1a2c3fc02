"""The trip protocol on a trace that ends in motion: the front car brakes to rest first."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import (
    Config,
    ConfigError,
    SimulationConfig,
    VehicleConfig,
    config_from_mapping,
    hashed_fields,
)
from ecoacc_codegen.cycles import BUILTIN_CYCLES, DriveCycle, load_cycle
from ecoacc_codegen.dp.oracle import oracle_profile
from ecoacc_codegen.model import build_models
from ecoacc_codegen.rl.artifact import settings_hash
from ecoacc_codegen.rl.env import EcoAccEnv
from ecoacc_codegen.simulation.policy import IdmPolicy
from ecoacc_codegen.simulation.simulator import front_speeds, simulate, simulate_front
from ecoacc_codegen.simulation.trip import trip_end_braking, trip_front_profile

END_MPS = 22.0


def ends_moving(name: str = "ends_moving") -> DriveCycle:
    """60 s: 0 -> 22 m/s in 20 s, then 22 m/s until the trace stops."""
    t = np.arange(61.0)
    return DriveCycle(name, t, np.minimum(1.1 * t, END_MPS), "test")


def write_csv(trace: DriveCycle, path):
    """The trace as a user CSV (exact floats)."""
    samples = zip(trace.time_s.tolist(), trace.speed_mps.tolist(), strict=True)
    rows = [f"{t!r},{v!r}" for t, v in samples]
    path.write_text("time_s,speed_mps\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


@pytest.fixture(scope="module")
def heavy():
    """The 2200 kg car on which the old protocol's instant stop made IDM crash."""
    config = Config().replace(vehicle=VehicleConfig(mass_kg=2200.0))
    return config, build_models(config)


def test_the_front_profile_brakes_at_the_keys_rate_then_stays_parked(config):
    sim = config.simulation
    assert sim.trip_end_decel_mps2 == 2.5
    trace = ends_moving()
    profile = trip_front_profile(trace, sim.time_step_s, sim.trip_end_decel_mps2)
    n = trace.speed_mps.size
    np.testing.assert_array_equal(profile.speed_mps[:n], trace.speed_mps)
    tail = profile.speed_mps[n - 1 :]
    steps = math.ceil(END_MPS / 2.5)  # 9: 22 -> 19.5 -> ... -> 2 -> 0
    assert tail.size == steps + 1 and tail[-1] == 0.0
    np.testing.assert_allclose(np.diff(tail)[:-1], -2.5)
    assert -2.5 <= np.diff(tail)[-1] < 0.0
    assert np.all(np.diff(profile.time_s) == 1.0)
    after = [front_speeds(profile, profile.speed_mps.size - 1 + i) for i in range(5)]
    assert after == [(0.0, 0.0)] * 5


def test_the_rate_is_the_config_key(config):
    sim = dataclasses.replace(config.simulation, trip_end_decel_mps2=5.5)
    profile = trip_front_profile(ends_moving(), sim.time_step_s, sim.trip_end_decel_mps2)
    assert profile.speed_mps[-5:].tolist() == [22.0, 16.5, 11.0, 5.5, 0.0]


def test_idm_on_a_heavy_car_completes_the_trip_without_collision(heavy):
    config, models = heavy
    idm = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    m = simulate(idm, ends_moving(), models, config, "trip").metrics
    assert m["collisions"] == 0
    assert m["min_gap_m"] > 1.0
    assert m["trip_completed"] is True
    assert m["final_speed_mps"] == 0.0


def test_the_front_run_covers_the_braking_too(models, config):
    trace = ends_moving()
    run = simulate_front(trace, models, config, "trip")
    braking = trip_end_braking(trace, 2.5)
    assert braking is not None
    traj = run.trajectory
    assert traj["speed_mps"][-1] == 0.0
    # the trapezoid of the stepped ramp: 96.8 m exact, 97.0 m on the 1 s grid
    assert traj["distance_m"][-1] == pytest.approx(trace.distance_m + braking.distance_m, abs=0.5)
    assert run.metrics["trace_deficit_steps"] == 0
    paper = simulate_front(trace, models, config, "paper")
    assert paper.trajectory["distance_m"][-1] == pytest.approx(trace.distance_m, rel=1e-9)


def test_a_trip_on_a_trace_that_ends_in_motion_logs_one_warning(models, config, caplog):
    with caplog.at_level("WARNING", logger="ecoacc_codegen"):
        simulate_front(ends_moving(), models, config, "trip")
        simulate_front(ends_moving(), models, config, "paper")
        simulate_front(load_cycle("hwfet"), models, config, "trip")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "cycle 'ends_moving' ends at 22.0 m/s, not at rest: under the trip protocol the front "
        "car then brakes at 2.5 m/s² to rest (8.8 s, 97 m) and stays parked"
    ]


@pytest.mark.parametrize("name", sorted(BUILTIN_CYCLES))
def test_builtin_cycles_end_at_rest_and_keep_their_profiles(name, config):
    dt = config.simulation.time_step_s
    trace = load_cycle(name).resample(dt)
    assert trip_end_braking(trace, 2.5) is None
    assert trip_front_profile(trace, dt, 2.5) is trace  # the very same samples
    old_oracle = np.concatenate([trace.speed_mps, np.zeros(math.ceil(300.0 / dt))])
    np.testing.assert_array_equal(oracle_profile(trace, config, "trip"), old_oracle)


def test_the_oracle_sees_the_simulators_profile_then_the_parked_car(config):
    trace = ends_moving()
    profile = oracle_profile(trace, config, "trip")
    front = trip_front_profile(trace, 1.0, 2.5).speed_mps
    assert profile.size == trace.speed_mps.size + 300
    np.testing.assert_array_equal(profile[: front.size], front)
    assert np.all(profile[front.size :] == 0.0)


def test_the_rl_environment_brakes_the_front_car_in_trip_episodes(tmp_path, models, config):
    trace = ends_moving()
    path = write_csv(trace, tmp_path / "ends_moving.csv")
    env = EcoAccEnv(config, cycles=[str(path)], action_kind="discrete", models=models)
    expected = trip_front_profile(trace, 1.0, 2.5).speed_mps
    for trip, front in ((True, expected), (False, trace.speed_mps)):
        env.reset(seed=0, options={"cycle": "ends_moving", "exploring_start": False, "trip": trip})
        seen = [env.measurement().front_speed_mps]
        for _ in range(front.size - 1):
            _, _, terminated, truncated, _ = env.step(0)
            seen.append(env.measurement().front_speed_mps)
            if terminated or truncated:
                break
        np.testing.assert_array_equal(seen[: front.size], front[: len(seen)])
        if not trip:
            assert truncated and len(seen) == front.size  # the paper episode ends with the trace


def test_the_key_is_checked_and_hash_neutral_at_its_default():
    assert "trip_end_decel_mps2" not in hashed_fields("simulation", SimulationConfig())
    assert settings_hash(Config()) == "19f8ba61"  # the shipped all-cycles models' key
    faster = Config().replace(simulation=SimulationConfig(trip_end_decel_mps2=3.0))
    assert settings_hash(faster) != "19f8ba61"
    with pytest.raises(ConfigError, match="trip_end_decel_mps2' must be > 0"):
        config_from_mapping({"simulation": {"trip_end_decel_mps2": 0.0}})


def test_cycles_says_when_a_trace_does_not_end_at_rest(tmp_path, capsys):
    trace = ends_moving()
    path = write_csv(trace, tmp_path / "ends_moving.csv")
    assert main(["cycles", str(path), "hwfet"]) == 0
    out = capsys.readouterr().out
    notes = [line for line in out.splitlines() if line.startswith("note:")]
    assert notes == [
        "note: cycle 'ends_moving' ends at 22.0 m/s, not at rest: under the trip protocol the "
        "front car then brakes at 2.5 m/s² to rest (8.8 s, 97 m) and stays parked"
    ]
