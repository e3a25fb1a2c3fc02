"""Closed-loop simulator: front reference run, IDM, protocols, limits the policy cannot break."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecoacc_codegen.config import Config, ConstraintsConfig, SimulationConfig
from ecoacc_codegen.cycles import DriveCycle, load_cycle
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import HEADLINE_KEYS, evaluate
from ecoacc_codegen.simulation.metrics import margin_violations
from ecoacc_codegen.simulation.policy import IdmPolicy, MotorBrake, NetForce, Observation
from ecoacc_codegen.simulation.simulator import simulate, simulate_front

CYCLES = ("hwfet", "us06", "wltc3b")


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


class ScriptedPolicy:
    """Returns the actions of a function of the observation (for tests)."""

    def __init__(self, fn, name="scripted"):
        self.fn, self.name, self.seen = fn, name, []

    def reset(self):
        self.seen = []

    def act(self, obs: Observation):
        self.seen.append(obs)
        return self.fn(obs)


def test_margin_violations_count_the_samples_inside_the_smallest_gap_but_not_collided():
    gap, speed = np.array([0.0, 3.0, 4.0, 5.0, 30.0]), np.array([1.0, 2.0, 2.0, 2.0, 20.0])
    road = ConstraintsConfig(standstill_gap_m=2.0, time_gap_s=1.0)
    assert margin_violations(gap, speed, road) == 2  # 3 and 4 m at 2 m/s: d <= 2 + 1.0 v
    assert margin_violations(gap, speed, Config().constraints) == 0  # the paper's d > 0 only


@pytest.mark.parametrize("name", CYCLES)
def test_front_run_covers_the_cycle(name, models, config):
    cycle = load_cycle(name)
    run = simulate_front(cycle, models, config)
    m = run.metrics
    assert m["duration_s"] == pytest.approx(cycle.duration_s)
    assert m["distance_m"] == pytest.approx(cycle.distance_m, rel=1e-3)
    if name != "us06":  # us06 asks for more than 75 kW twice: the plant limits it
        assert m["distance_m"] == pytest.approx(cycle.distance_m, rel=1e-9)
        assert m["limit_violations"] == 0
    assert m["energy_kWh"] > 0 and m["model_energy_kWh"] > 0
    assert m["min_gap_m"] is None and m["collisions"] is None


def test_us06_front_run_is_limited_where_the_motor_cannot_follow(models, config):
    run = simulate_front(load_cycle("us06"), models, config)
    assert run.metrics["limit_violations"] == 2
    power = run.trajectory["motor_force_N"] * run.trajectory["speed_mps"][:-1]
    assert np.max(power) < 76e3  # 75 kW motor


def test_the_front_run_says_how_far_it_fell_short_of_its_trace(models, config):
    us06 = simulate_front(load_cycle("us06"), models, config).metrics
    assert us06["trace_deficit_steps"] == 2
    assert 0.1 < us06["trace_max_speed_deficit_mps"] < 0.5
    assert 0.0 < us06["trace_distance_short_m"] < 1.0
    hwfet = simulate_front(load_cycle("hwfet"), models, config).metrics
    assert hwfet["trace_deficit_steps"] == 0
    assert abs(hwfet["trace_distance_short_m"]) < 1e-6


def test_a_trace_beyond_the_top_speed_is_a_warning(models, config, caplog):
    cycle = DriveCycle(
        "too_fast",
        np.arange(0.0, 21.0),
        np.interp(np.arange(21.0), [0, 10, 20], [0, 300, 0]),
        "test",
    )
    with caplog.at_level("WARNING", logger="ecoacc_codegen"):
        run = simulate_front(cycle, models, config)
    assert "beyond the vehicle's top speed of 40.0 m/s" in caplog.text
    assert run.metrics["trace_max_speed_deficit_mps"] > 200.0
    assert np.max(run.trajectory["speed_mps"]) <= config.constraints.speed_max_mps


@pytest.mark.parametrize("protocol", ["paper", "trip"])
@pytest.mark.parametrize("name", CYCLES)
def test_idm_follows_without_collision(name, protocol, models, config):
    policy = IdmPolicy(config.idm, models, config.simulation.time_step_s)
    m = simulate(policy, load_cycle(name), models, config, protocol).metrics
    assert m["collisions"] == 0
    assert m["gap_violations"] == 0
    assert m["min_gap_m"] > 1.0
    assert m["min_time_gap_s"] > 1.0
    assert m["limit_violations"] == 0
    if protocol == "trip":
        assert m["trip_completed"] is True
        assert m["final_speed_mps"] == 0.0
        assert 0.0 < m["final_gap_m"] <= config.simulation.trip_stop_gap_m


def test_paper_protocol_ends_with_the_cycle(models, config):
    cycle = load_cycle("us06")
    run = simulate(IdmPolicy(config.idm, models, 1.0), cycle, models, config, "paper")
    assert run.trajectory["time_s"][-1] == pytest.approx(cycle.time_s[-1])
    assert len(run.trajectory["motor_force_N"]) == cycle.time_s.size - 1


def test_trip_protocol_times_out_for_a_host_that_stops_far_behind(models, config):
    stop_short = ScriptedPolicy(lambda obs: NetForce(-5000.0 if obs.gap_m > 100 else 0.0))
    short_cfg = config.replace(simulation=SimulationConfig(trip_timeout_s=60.0))
    cycle = load_cycle("hwfet")
    m = simulate(stop_short, cycle, models, short_cfg, "trip").metrics
    assert m["trip_completed"] is False
    assert m["duration_s"] == pytest.approx(cycle.duration_s + 60.0)


def test_observation_carries_only_measurements(models, config):
    policy = ScriptedPolicy(lambda obs: NetForce(500.0))
    cycle = load_cycle("hwfet")
    simulate(policy, cycle, models, config)
    first = policy.seen[0]
    assert (first.time_s, first.gap_m, first.speed_mps) == (0.0, 50.0, 0.0)
    assert [o.front_speed_mps for o in policy.seen[:10]] == pytest.approx(cycle.speed_mps[:10])


@pytest.mark.parametrize(
    "action",
    [
        NetForce(1e9),
        NetForce(-1e9),
        NetForce(math.nan),
        NetForce(math.inf),
        MotorBrake(1e9, 0.0),
        MotorBrake(-1e9, 0.0),
        MotorBrake(3000.0, 3000.0),
        MotorBrake(0.0, 1e9),
        MotorBrake(0.0, -500.0),
        MotorBrake(math.nan, math.nan),
    ],
    ids=lambda a: repr(a),
)
def test_simulator_enforces_actuator_limits(action, models, config):
    run = simulate(ScriptedPolicy(lambda obs: action), load_cycle("us06"), models, config)
    traj = run.trajectory
    v_mean = 0.5 * (traj["speed_mps"][1:] + traj["speed_mps"][:-1])
    fm, fb = traj["motor_force_N"], traj["brake_force_N"]
    assert np.all(np.isfinite(fm)) and np.all(np.isfinite(fb))
    assert np.all(fm <= models.plant.force_max_N(v_mean) + 1.0)
    assert np.all(fm >= models.plant.force_min_N(v_mean) - 1.0)
    assert np.all((fb >= 0.0) & (fb <= models.vehicle.brake_force_max_N))
    assert np.all(fm * fb <= 0.0)
    assert np.all(traj["speed_mps"] >= 0.0)
    assert np.all(traj["speed_mps"] <= config.constraints.speed_max_mps + 1e-9)
    assert np.all(np.isfinite(traj["plant_energy_J"]))
    assert run.metrics["limit_violations"] > 0


def test_standing_still_costs_nothing(models, config):
    cycle = DriveCycle("parked", np.arange(0.0, 30.0), np.zeros(30), "test")
    run = simulate(ScriptedPolicy(lambda obs: NetForce(0.0)), cycle, models, config)
    assert run.metrics["energy_kWh"] == 0.0
    assert run.metrics["distance_m"] == 0.0
    assert run.metrics["limit_violations"] == 0


def test_evaluation_rows_have_the_json_contract(models, config):
    result = evaluate(["front", "idm"], ["us06"], ["paper", "trip"], config, models, progress=False)
    assert [(r["policy"], r["protocol"]) for r in result.rows] == [
        ("front", "paper"),
        ("idm", "paper"),
        ("front", "trip"),
        ("idm", "trip"),
    ]
    for row in result.rows:
        assert list(row)[: len(HEADLINE_KEYS)] == list(HEADLINE_KEYS)
    assert result.rows[0]["ratio_vs_front_pct"] == pytest.approx(100.0)
    idm = result.rows[1]
    assert idm["ratio_vs_front_pct"] == pytest.approx(
        100.0 * idm["km_per_kWh"] / result.rows[0]["km_per_kWh"]
    )
