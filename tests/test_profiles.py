"""Constraint profiles: the road profile's keys, its refusals, the comfort limits and the
controllers on it (coarse grids: behaviour, not the figures)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from coarse_config import COARSE

from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.cycles import DriveCycle
from ecoacc_codegen.dp.grid import UniformAxis
from ecoacc_codegen.dp.moves import fallback_next_speed_mps, grid_moves, on_far_side, step_cost
from ecoacc_codegen.errors import ConfigError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate
from ecoacc_codegen.simulation.comfort import (
    ComfortLimitedPolicy,
    ComfortLimiter,
    DelayPrediction,
    braking_jerk_limit_mps3,
    comfort_feasible,
    decel_limit_mps2,
    has_comfort_limits,
    has_command_layer,
    safe_next_speed_mps,
    safety_standstill_gap_m,
    without_comfort,
)
from ecoacc_codegen.simulation.metrics import braking_jerk_mps3, comfort_metrics
from ecoacc_codegen.simulation.policy import NetForce, Observation
from ecoacc_codegen.step_api import Status

ROAD = load_config("builtin:road")
ROAD_FAR_PRICE_J_PER_M = ROAD.constraints.gap_max_price_J_per_m


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


def test_the_road_profile_sets_every_limit():
    c = ROAD.constraints
    assert (c.gap_max_m, c.standstill_gap_m, c.time_gap_s) == (150.0, 2.0, 1.0)
    assert (c.accel_max_mps2, c.decel_max_mps2, c.decel_max_low_speed_mps2) == (2.0, 3.5, 5.0)
    assert (c.jerk_max_mps3, c.jerk_max_low_speed_mps3) == (2.5, 5.0)
    assert has_comfort_limits(c) and not has_comfort_limits(Config().constraints)
    assert ROAD.vehicle == Config().vehicle  # a profile, not a car
    # its oracle is priced as the plant charges (test_plant_pricing: that one is the bound)
    assert (ROAD.oracle.energy, Config().oracle.energy) == ("plant", "controller")


def test_a_users_file_starts_from_the_road_profile(write_file):
    path = write_file('base = "builtin:road"\n[constraints]\ngap_max_m = 200.0\n')
    config = load_config(path)
    assert config.constraints.gap_max_m == 200.0
    assert config.constraints.time_gap_s == 1.0  # from the base
    assert config.dp.gap_step_m == ROAD.dp.gap_step_m


def test_a_base_file_relative_to_the_including_one(write_file):
    write_file("[vehicle]\nmass_kg = 1800.0\n", "cars/heavy.toml")
    path = write_file('base = "heavy.toml"\n[constraints]\ntime_gap_s = 1.5\n', "cars/mine.toml")
    config = load_config(path)
    assert (config.vehicle.mass_kg, config.constraints.time_gap_s) == (1800.0, 1.5)


@pytest.mark.parametrize(
    ("constraints", "names"),
    [
        ({"gap_max_m": 40.0, "time_gap_s": 1.0, "standstill_gap_m": 2.0}, "gap_max_m"),
        ({"decel_max_mps2": -1.0}, "decel_max_mps2"),
        ({"accel_max_mps2": -0.5}, "accel_max_mps2"),
        ({"decel_max_mps2": 3.5, "decel_max_low_speed_mps2": 2.0}, "decel_max_low_speed"),
        ({"jerk_max_mps3": 2.5}, "jerk_max_low_speed_mps3"),
        ({"low_speed_mps": 25.0}, "low_speed_mps"),
    ],
)
def test_a_mis_set_profile_is_refused_in_one_line(constraints, names):
    with pytest.raises(ConfigError) as err:
        config_from_mapping({"constraints": constraints}, source="p.toml")
    message = str(err.value)
    assert "\n" not in message and message.startswith("p.toml: ") and names in message


def test_a_base_that_names_itself_is_refused(write_file):
    path = write_file('base = "loop.toml"\n', "loop.toml")
    with pytest.raises(ConfigError, match="nested 'base'"):
        load_config(path)


def test_the_limits_follow_the_speed():
    c = ROAD.constraints
    assert decel_limit_mps2(c, np.array([0.0, 4.9, 5.0, 30.0])).tolist() == [5.0, 5.0, 3.5, 3.5]
    assert braking_jerk_limit_mps3(c, 2.0) == 5.0
    assert braking_jerk_limit_mps3(c, 12.5) == pytest.approx(3.75)
    assert braking_jerk_limit_mps3(c, 30.0) == 2.5
    assert math.isinf(braking_jerk_limit_mps3(Config().constraints, 10.0))
    v, v_next = np.array([20.0, 20.0, 20.0, 3.0]), np.array([22.0, 22.1, 16.4, 0.0])
    assert comfort_feasible(c, v, v_next, 1.0).tolist() == [True, False, False, True]


def test_the_jerk_state_bounds_how_fast_braking_grows():
    limiter = ComfortLimiter(ROAD.constraints, 1.0)
    limiter.observe(25.0)
    assert limiter.bounds(25.0) == pytest.approx((22.5, 27.0))  # jerk 2.5 from a = 0
    limiter.observe(22.5)  # a = -2.5
    assert limiter.bounds(22.5) == pytest.approx((19.0, 24.5))  # then the 3.5 m/s² limit
    limiter.observe(24.5)  # accelerating: braking may start from a = 0 again
    assert limiter.bounds(24.5)[0] == pytest.approx(22.0)


def test_the_dp_moves_keep_the_comfort_limits(models):
    axis = UniformAxis(0.0, 1.0, 41)
    moves = grid_moves(models, axis, 1.0, ROAD.constraints)
    accel = (moves.next_speed_mps - axis.points[:, None])[moves.feasible]
    assert accel.max() <= 2.0 + 1e-9 and accel.min() >= -5.0 - 1e-9
    paper = grid_moves(models, axis, 1.0, Config().constraints)
    assert (paper.next_speed_mps - axis.points[:, None])[paper.feasible].min() < -5.0
    car = step_cost(models, 30.0, 24.0, 1.0, without_comfort(ROAD.constraints))
    assert car.feasible and not step_cost(models, 30.0, 24.0, 1.0, ROAD.constraints).feasible


def test_the_far_side_fallback_never_brakes(models):
    """Near the largest gap with the front car pulling away: hold or speed up, gently."""
    paper = Config().constraints
    cand = np.linspace(0.0, 24.0, 49)
    assert on_far_side(paper, 1999.0, 20.0) and not on_far_side(paper, 30.0, 20.0)
    far = fallback_next_speed_mps(models, paper, (1999.0, 20.0, 25.0), cand, 1.0)
    assert far == pytest.approx(21.0)
    assert fallback_next_speed_mps(models, paper, (1999.0, 25.0, 20.0), cand, 1.0) == 25.0
    near = fallback_next_speed_mps(models, paper, (5.0, 20.0, 10.0), cand, 1.0)
    assert near < 20.0 - 5.0  # brakes hardest, beyond any comfort limit


def test_metrics_measure_the_braking_jerk_and_the_violations():
    accel = np.array([0.0, -2.0, -5.0, 1.0, -1.0])
    assert braking_jerk_mps3(accel, 1.0).tolist() == [2.0, 3.0, -6.0, 1.0]
    speed = np.array([20.0, 20.0, 18.0, 13.0, 14.0, 13.0])
    traj = {"speed_mps": speed, "flagged": np.zeros(5, dtype=bool)}
    m = comfort_metrics(traj, ROAD.constraints, 1.0)
    assert (m["max_decel_mps2"], m["max_braking_jerk_mps3"]) == (5.0, 3.0)
    assert m["comfort_violations"] == 1  # 5 m/s² at 18 m/s with jerk 3 (one step)
    traj["flagged"][2] = True
    assert comfort_metrics(traj, ROAD.constraints, 1.0)["comfort_violations"] == 0


class _Brake:
    name = "brake"

    def reset(self):
        pass

    def act(self, obs):
        return NetForce(-12000.0)  # about 7.5 m/s² on the default car


def test_the_comfort_layer_limits_a_hard_brake_unless_safety_needs_it(models):
    policy = ComfortLimitedPolicy(_Brake(), models, ROAD.constraints, 1.0)
    policy.reset()
    policy.act(Observation(0.0, 100.0, 25.0, 25.0))  # far behind, same speed: comfort
    assert not policy.last_step_infeasible
    policy.reset()
    policy.act(Observation(0.0, 20.0, 25.0, 10.0))  # closing in fast: the hard brake stands
    assert policy.last_step_infeasible


def test_the_safety_check_caps_the_next_speed_where_the_host_could_not_stop():
    c = ROAD.constraints  # front and host 6 m/s², no extra reaction time
    gap, v, vf = 20.0, 25.0, 15.0
    v1 = safe_next_speed_mps(c, gap, v, vf, 1.0)
    stop_m = gap + vf**2 / 12.0 - 0.5 * (v + v1) - v1**2 / 12.0
    assert stop_m == pytest.approx(c.standstill_gap_m + c.safety_gap_error_m)  # d0 > 6/8 m
    assert safety_standstill_gap_m(Config().constraints, 1.0) == pytest.approx(6.0 / 8.0 + 0.5)
    assert 0.0 < v1 < v
    assert safe_next_speed_mps(c, 0.5, 30.0, 0.0, 1.0) == 0.0  # nothing passes: brake hardest
    off = dataclasses.replace(c, safety_front_decel_mps2=0.0)
    assert math.isinf(safe_next_speed_mps(off, gap, v, vf, 1.0))
    slower = dataclasses.replace(c, safety_reaction_s=0.5)
    assert safe_next_speed_mps(slower, gap, v, vf, 1.0) < v1
    driven = safe_next_speed_mps(c, gap, v, vf, 1.0, travelled_m=5.0)
    assert driven == pytest.approx(safe_next_speed_mps(c, gap - 5.0, v, vf, 1.0))


def test_the_paper_profile_checks_every_command_too():
    c = Config().constraints
    assert c.safety_front_decel_mps2 > 0.0 and has_command_layer(c)
    assert not has_comfort_limits(c)  # the check alone: the paper's moves stand


def test_the_check_takes_off_what_the_host_drove_since_the_measurement():
    delays = DelayPrediction(measurement_steps=2, actuator_steps=0, dt_s=1.0)
    delays.observe(20.0)
    assert delays.travelled_m(20.0) == pytest.approx(40.0)  # unknown steps at the top speed
    for v in (18.0, 16.0):
        delays.observe(v)
    assert delays.travelled_m(16.0) == pytest.approx(19.0 + 17.0)


def test_a_command_sent_late_is_judged_from_the_speed_it_will_act_at():
    delays = DelayPrediction(measurement_steps=0, actuator_steps=2, dt_s=1.0)
    assert delays.start_speed_mps(20.0) == 20.0  # nothing sent yet: the speed holds
    assert delays.travelled_m(20.0) == pytest.approx(40.0)
    delays.send(18.0)
    delays.send(15.0)
    assert delays.start_speed_mps(20.0) == 15.0
    assert delays.travelled_m(20.0) == pytest.approx(19.0 + 16.5)


def test_a_biased_range_rate_cannot_hide_a_stopped_car():
    delays = DelayPrediction(measurement_steps=0, actuator_steps=0, dt_s=1.0)
    delays.observe(2.0)
    assert delays.plausible_front_speed_mps(10.0, 0.5) == 0.5  # no rate yet
    delays.observe(2.0)
    # the gap shrank by the host's 2 m: the front car stands, whatever its speed reads
    assert delays.plausible_front_speed_mps(8.0, 0.5) == 0.0
    delays.observe(2.0)
    assert delays.plausible_front_speed_mps(8.0, 0.5) == 0.5  # the rate agrees: as measured


def test_the_command_layer_knows_the_delays(models):
    c = dataclasses.replace(ROAD.constraints, safety_measurement_delay_s=1.0)
    prompt, late = (ComfortLimitedPolicy(_Hold(), models, k, 1.0) for k in (ROAD.constraints, c))
    commands = []
    for policy in (prompt, late):
        policy.act(Observation(0.0, 35.0, 20.0, 20.0))
        commands.append(policy.act(Observation(1.0, 35.0, 20.0, 20.0)))
    # the same reading, but a second old for ``late``: the host has driven 20 m of it since
    assert not prompt.last_step_infeasible and commands[0] == NetForce(0.0)
    assert late.last_step_infeasible and commands[1].force_N < 0.0


class _Hold:
    name = "hold"
    last_step_infeasible = False

    def reset(self):
        pass

    def act(self, obs):
        return NetForce(0.0)


def test_the_layer_replaces_a_command_that_fails_the_check(models):
    policy = ComfortLimitedPolicy(_Hold(), models, ROAD.constraints, 1.0)
    policy.reset()
    action = policy.act(Observation(0.0, 200.0, 20.0, 20.0))
    assert action == NetForce(0.0) and not policy.last_step_infeasible
    action = policy.act(Observation(1.0, 12.0, 20.0, 5.0))  # the front car far slower, close
    assert policy.last_step_infeasible and action.force_N < -5000.0


def test_comfort_braking_never_undoes_the_check(models):
    """A controller that brakes harder than comfort allows but not as hard as the check asks
    is braked at the check's cap, flagged: the comfort limit raised it above the cap."""
    from ecoacc_codegen.simulation.comfort import CommandLayer, needs_hard_brake
    from ecoacc_codegen.simulation.policy import command_for_speed

    c, v, vf = ROAD.constraints, 20.0, 5.0
    low = v - float(decel_limit_mps2(c, v))  # the comfort limit's next speed: 16.5 m/s
    gaps = np.arange(20.0, 80.0, 0.05)
    safe = np.array([safe_next_speed_mps(c, d, v, vf, 1.0) for d in gaps])
    usable = (safe > 15.2) & (safe < low - 0.1)
    usable &= ~np.array([needs_hard_brake(c, d, v, vf) for d in gaps])
    assert usable.any()
    gap = float(gaps[usable][0])
    layer = CommandLayer(models, c, 1.0)
    wanted = command_for_speed(models, v, 15.0, 1.0)  # 5 m/s², between comfort and the cap
    action, flagged = layer.apply(Observation(0.0, gap, v, vf), wanted, False)
    next_mps = v + action.force_N / models.vehicle.mass_kg  # roughly: below the cap
    assert flagged and next_mps < low
    assert action.force_N == pytest.approx(
        command_for_speed(models, v, float(safe[usable][0]), 1.0).force_N
    )


def test_the_check_judges_a_motor_command_by_what_the_motor_delivers(models):
    """Regeneration asked beyond the motor's limit at speed brakes less than asked: the
    check judges the command by the force the actuators deliver, and caps it."""
    from ecoacc_codegen.model import expressions as ex
    from ecoacc_codegen.simulation.comfort import CommandLayer
    from ecoacc_codegen.simulation.policy import MotorBrake

    c, v, vf = Config().constraints, 29.4, 20.0
    asked_N, delivered_N = -4200.0, float(models.controller.force_min_N(v))
    assert asked_N < delivered_N  # beyond what the motor regenerates at 29.4 m/s
    asked, delivered = (
        float(ex.mean_speed_step(v, f, models.vehicle, 1.0, ex.NUMPY))
        for f in (asked_N, delivered_N)
    )
    gaps = np.arange(10.0, 80.0, 0.05)
    safe = np.array([safe_next_speed_mps(c, d, v, vf, 1.0) for d in gaps])
    between = (safe > asked + 0.05) & (safe < delivered - 0.05)
    assert between.any()
    layer = CommandLayer(models, c, 1.0)
    command = MotorBrake(asked_N, 0.0)
    action, flagged = layer.apply(Observation(0.0, float(gaps[between][0]), v, vf), command, False)
    assert flagged and action != command


def _road_coarse(**constraints) -> Config:
    mapping = {**COARSE, "dp": {**COARSE["dp"], "gap_step_m": 10.0}}
    config = config_from_mapping(mapping)
    return config.replace(
        constraints=dataclasses.replace(ROAD.constraints, **constraints),
        oracle=dataclasses.replace(config.oracle, gap_step_m=5.0),
    )


@pytest.mark.slow
def test_the_road_profiles_controllers_keep_its_window_and_limits(models, tmp_path):
    """On every cycle: no collision, the gap within the window (IDM may come inside its
    smallest gap), no step beyond the comfort limits that no safety intervention flagged, and
    nobody above the oracle."""
    result = evaluate(
        ["front", "idm", "dp1", "dp2", "oracle"],
        ["hwfet", "us06", "wltc3b"],
        ["trip"],
        _road_coarse(),
        models,
        progress=False,
        artifacts_dir=tmp_path,
    )
    rows = {(r["policy"], r["cycle"]): r for r in result.rows}
    for (name, cycle), row in rows.items():
        if name == "front":
            continue
        assert row["collisions"] == 0 and row["comfort_violations"] == 0, (name, cycle)
        assert row["max_gap_m"] <= 150.0 and row["trip_completed"], (name, cycle)
        if name != "idm":  # the baseline's own s0 + v T is a target, not a bound
            assert row["margin_violations"] == 0, (name, cycle)  # d > 2 + 1.0 v
        oracle = rows[("oracle", cycle)]["km_per_kWh"]
        assert row["km_per_kWh"] <= oracle * (1 + 1e-9), (name, cycle)
    for cycle in ("hwfet", "us06", "wltc3b"):
        assert rows[("oracle", cycle)]["gap_violations"] == 0


@pytest.mark.slow
def test_the_road_profiles_tables_fit_64_kib_within_the_coding_tolerance(models, tmp_path):
    """The exporter's coding rule on the road profile's own table: DP-I and DP-II on the
    coded tables (each at most 64 KiB) within 0.2 % of km/kWh of the float64 tables."""
    from ecoacc_codegen.dp.expected import expected_value_table
    from ecoacc_codegen.dp.table import ensure_value_table, training_cycles
    from ecoacc_codegen.verify.coding import ROM_BUDGET_BYTES, TOLERANCE_PCT, choose_coding

    table = ensure_value_table(ROAD, models, training_cycles(ROAD), tmp_path / "dp", progress=False)
    expected = expected_value_table(table, ROAD)
    chosen = choose_coding(table, expected, models, ROAD, "uint16", lambda _: None)
    taken = chosen.report()["candidates"][-1]
    assert chosen.within_tolerance, taken
    assert taken["largest_change_pct"] <= TOLERANCE_PCT
    assert max(taken["rom_bytes"]) <= ROM_BUDGET_BYTES


@pytest.mark.slow
def test_the_priced_far_limit_saves_more_inside_the_window(models, tmp_path):
    """On a coarse road grid, US06 and WLTC 3b (trip): with the far limit priced, DP-I and
    DP-II save more than with it hard, beat IDM and still keep the window."""
    hard, priced = (
        _road_coarse(gap_max_price_J_per_m=price) for price in (0.0, ROAD_FAR_PRICE_J_PER_M)
    )
    names, cycles = ["idm", "dp1", "dp2"], ["us06", "wltc3b"]
    runs = {
        label: {
            (r["policy"], r["cycle"]): r
            for r in evaluate(names, cycles, ["trip"], config, models, False, tmp_path).rows
        }
        for label, config in (("hard", hard), ("priced", priced))
    }
    for name in ("dp1", "dp2"):
        for cycle in cycles:
            row = runs["priced"][(name, cycle)]
            assert row["km_per_kWh"] > runs["hard"][(name, cycle)]["km_per_kWh"], (name, cycle)
            assert row["km_per_kWh"] > runs["priced"][("idm", cycle)]["km_per_kWh"], (name, cycle)
            assert row["gap_violations"] == 0 and row["collisions"] == 0, (name, cycle)


def test_a_trace_that_pulls_away_is_followed_without_phantom_braking(models, tmp_path):
    """The front car speeds up from 20 to 30 m/s at the window's edge: DP-I and DP-II
    never brake for the gap."""
    t = np.arange(0.0, 121.0)
    speed = np.clip(20.0 + 0.5 * (t - 20.0), 20.0, 30.0)
    speed[-15:] = np.linspace(30.0, 0.0, 15)
    cycle = DriveCycle("pull-away", t, speed, "test")
    config = _road_coarse()
    config = config.replace(
        simulation=dataclasses.replace(
            config.simulation, initial_gap_m=140.0, initial_speed_mps=20.0
        )
    )
    result = evaluate(
        ["dp1", "dp2"], [cycle], ["paper"], config, models, progress=False, artifacts_dir=tmp_path
    )
    for run in result.runs:
        accel = np.diff(run.trajectory["speed_mps"])
        assert run.metrics["collisions"] == 0, run.policy
        assert accel[:100].min() >= -1.0, (run.policy, accel[:100].min())


@pytest.mark.slow
@pytest.mark.parametrize(
    "constraints",
    [
        {},
        {
            "accel_max_mps2": 0.0,
            "decel_max_mps2": 0.0,
            "decel_max_low_speed_mps2": 0.0,
            "jerk_max_mps3": 0.0,
            "jerk_max_low_speed_mps3": 0.0,
        },
        {"safety_measurement_delay_s": 1.0, "safety_actuator_delay_s": 2.0},
    ],
    ids=["road", "safety-only", "delays"],
)
def test_the_exported_steps_keep_the_comfort_limits_as_python_does(tmp_path, constraints):
    """DP-I and DP-II exported for a coarse road profile (and for its safety check alone):
    the C's command layer and far-side fallback take the Python reference's decisions, step
    by step."""
    from c_harness import build, command_lines, have, run_harness, step_outputs

    from ecoacc_codegen.export import exporter
    from ecoacc_codegen.verify.checks import export_checked
    from ecoacc_codegen.verify.golden import write_golden

    if not have("gcc"):
        pytest.skip("gcc not installed: run scripts/setup.sh")
    config = _road_coarse(**constraints)
    request = exporter.ExportRequest(policies=("dp1", "dp2"), closed_loop=False, explicit=True)
    out, art = tmp_path / "out", tmp_path / "art"
    export_checked(config, art, out, request, progress=lambda _: None)
    write_golden(out, tmp_path / "golden", config, art)
    binary = build(out, tmp_path / "build", "gcc")
    for name in ("dp1", "dp2"):
        data = json.loads((tmp_path / "golden" / f"{name}.json").read_text())
        got = step_outputs(run_harness(binary, command_lines(name, data["inputs"])))
        want = np.array(data["outputs"])
        np.testing.assert_array_equal(got[:, 2], want[:, 2], err_msg=f"{name}: status")
        np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=1e-9, atol=1e-6)
        flagged = (want[:, 2].astype(int) & int(Status.NO_FEASIBLE)) != 0
        assert flagged.any() and not flagged.all()  # the safety paths ran, not only them


@pytest.mark.parametrize("road", [True, False], ids=["road", "paper"])
def test_the_rl_environment_passes_every_action_through_the_layer(road):
    """A full brake at 25 m/s, 100 m behind a front car at 25 m/s: on the road profile the
    jerk limit lets the speed fall by 2.5 m/s in the first step; the paper's lets it brake."""
    from ecoacc_codegen.rl.env import EcoAccEnv

    env = EcoAccEnv(ROAD if road else Config(), cycles=["hwfet"], action_kind="continuous")
    env.reset(seed=0, options={"exploring_start": False, "trip": False})
    env._k, env._speed, env._gap = 300, 25.0, 100.0  # cruising (HWFET at 300 s: ~25 m/s)
    env.step(np.array([-1.0, 1.0], dtype=np.float32))  # full regeneration and friction brake
    drop_mps = 25.0 - env.speed_mps
    if road:
        assert drop_mps == pytest.approx(2.5, abs=1e-6)
    else:
        assert drop_mps > 5.0


@pytest.mark.parametrize("policy", ["dp1", "dp2", "adp", "dqn", "ddpg"])
def test_a_step_without_a_target_holds_the_speed(policy, models):
    """The golden data (the C matches it bit for bit): an input with the valid flag 0 and a
    measured own speed gives the command that holds that speed, flagged INPUT_INVALID."""
    from c_harness import golden

    from ecoacc_codegen.model import expressions as ex

    data = golden(policy)
    rows = [
        (x, y)
        for x, y in zip(data["inputs"], data["outputs"], strict=True)
        if x[3] == 0 and isinstance(x[1], float) and 0.0 < x[1] < 40.0
    ]
    assert rows, "the golden inputs hold a step without a target"
    for (_gap, speed, _front, _valid), (motor, brake, status) in rows:
        reached = ex.mean_speed_step(speed, motor - brake, models.vehicle, 1.0, ex.NUMPY)
        assert float(reached) == pytest.approx(speed, abs=1e-6)
        assert int(status) & int(Status.INPUT_INVALID)
