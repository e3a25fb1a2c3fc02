"""Scenario files, the scenario runner's events, measurement model and delays, avoidability,
and the ``ecoacc scenario`` commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.errors import ConfigError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.scenarios.avoidability import (
    brake_avoidable,
    combine_verdicts,
    cut_in_avoidable,
    smallest_avoidable_ttc_s,
    standstill_margin_holds,
)
from ecoacc_codegen.scenarios.runner import ScenarioRun, constraints_knowing_delays, run_scenario
from ecoacc_codegen.scenarios.spec import (
    RADAR_GAP_STD_M,
    load_scenario,
    scenario_from_mapping,
    shipped_scenarios,
)
from ecoacc_codegen.scenarios.suite import CStepPolicy, noise_cost_table
from ecoacc_codegen.simulation.comfort import with_comfort_limits
from ecoacc_codegen.simulation.policy import IdmPolicy, NetForce, command_for_speed


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


@pytest.fixture
def idm(config, models):
    return IdmPolicy(config.idm, models, config.simulation.time_step_s)


def scenario(events=(), speed=20.0, duration=40.0, gap=40.0, **extra):
    raw = {"trace": {"speed_mps": speed, "duration_s": duration}, "initial_gap_m": gap}
    return scenario_from_mapping({**raw, **extra, "event": list(events)}, "test.toml")


class Scripted:
    """Holds the host's speed until ``brake_at_s``, then asks for a hard braking force."""

    name = "scripted"

    def __init__(self, models, brake_at_s=1e9):
        self.models, self.brake_at_s, self.calls = models, brake_at_s, []

    def reset(self):
        self.calls = []

    def act(self, obs):
        self.calls.append(obs.time_s)
        if obs.time_s >= self.brake_at_s:
            return NetForce(-6000.0)
        return command_for_speed(self.models, obs.speed_mps, obs.speed_mps, 1.0)


# --- the file format -------------------------------------------------------------

BAD = [
    ("cycle = 'hwfet'\n[trace]\nspeed_mps = 1\nduration_s = 5\n", "exactly one of 'cycle'"),
    ("[trace]\nspeed_mps = 10\n", "'trace.duration_s' is required"),
    ("[trace]\nspeed_mps = -1\nduration_s = 5\n", "'trace.speed_mps' must be >= 0"),
    ("cycle = 'nowhere'\n", "'cycle': unknown cycle"),
    ("cycle = 'hwfet'\nspeed = 3\n", "unknown key 'speed'"),
    ("cycle = 'hwfet'\n[[event]]\nkind = 'swerve'\ntime_s = 1\n", "'event[0].kind' must be one"),
    ("cycle = 'hwfet'\n[[event]]\nkind = 'brake'\ntime_s = 1\n", "'event[0].decel_mps2' is req"),
    (
        "cycle = 'hwfet'\n[[event]]\nkind = 'cut_in'\ntime_s = 1\nspeed_mps = 3\n",
        "exactly one of 'gap_m' and 'ttc_s'",
    ),
    (
        "cycle = 'hwfet'\n[[event]]\nkind = 'cut_out'\ntime_s = 1\ngap_m = 3\n",
        "'event[0].gap_m' and 'event[0].speed_mps' go together",
    ),
    ("cycle = 'hwfet'\n[[event]]\nkind = 'dropout'\ntime_s = 1e6\nduration_s = 1\n", "after"),
    ("cycle = 'hwfet'\n[noise]\ngap_std_m = 'big'\n", "'noise.gap_std_m' must be a number"),
    ("cycle = 'hwfet'\n[noise]\nseed = -1\n", "'noise.seed' must be an integer"),
    ("cycle = 'hwfet'\nmeasurement_delay_s = -1\n", "'measurement_delay_s' must be >= 0"),
    ("cycle = [\n", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_a_bad_scenario_file_is_one_line_naming_the_file_and_key(text, message, write_file):
    path = write_file(text, "bad.toml")
    with pytest.raises(ConfigError) as caught:
        load_scenario(path)
    line = str(caught.value)
    assert str(path) in line and message in line and "\n" not in line


def test_a_delay_off_the_control_grid_is_refused_at_run_time(idm, models, config):
    with pytest.raises(ConfigError, match="'actuator_delay_s' must be a whole number"):
        run_scenario(idm, scenario(actuator_delay_s=0.5), models, config)


def test_the_shipped_suite_loads_and_covers_every_event_kind():
    scenarios = [load_scenario(p) for p in shipped_scenarios()]
    assert len(scenarios) >= 20
    kinds = {e.kind for s in scenarios for e in s.events}
    assert kinds == {"cut_in", "cut_out", "brake", "dropout"}
    assert any(s.noise.gap_std_m == RADAR_GAP_STD_M for s in scenarios)  # the radar defaults
    assert any(s.measurement_delay_s > 0 for s in scenarios)
    assert any(s.actuator_delay_s > 0 for s in scenarios)


# --- the events ------------------------------------------------------------------


def test_a_cut_in_changes_the_measured_gap_and_front_speed(idm, models, config):
    cut = {"kind": "cut_in", "time_s": 10.0, "gap_m": 15.0, "speed_mps": 18.0}
    traj = run_scenario(idm, scenario([cut]), models, config).trajectory
    k = int(np.searchsorted(traj["time_s"], 10.0))
    assert traj["measured_gap_m"][k - 1] > 30.0
    assert traj["measured_gap_m"][k] == pytest.approx(15.0)
    assert traj["front_speed_mps"][k:] == pytest.approx(18.0)  # it then drives at 18 m/s


def test_a_cut_in_at_a_ttc_lands_at_that_gap(idm, models, config):
    cut = {"kind": "cut_in", "time_s": 10.0, "ttc_s": 2.0, "speed_mps": 15.0}
    run = run_scenario(idm, scenario([cut]), models, config)
    k = int(np.searchsorted(run.trajectory["time_s"], 10.0))
    v = run.trajectory["speed_mps"][k]
    assert run.trajectory["gap_m"][k] == pytest.approx(2.0 * (v - 15.0))


def test_a_cut_out_to_no_car_is_time_without_target_and_the_speed_is_held(models, config):
    policy = Scripted(models)
    run = run_scenario(policy, scenario([{"kind": "cut_out", "time_s": 25.0}]), models, config)
    assert run.metrics["time_without_target_s"] == pytest.approx(15.0)
    assert max(policy.calls) < 25.0  # not asked without a target
    assert np.isnan(run.trajectory["gap_m"][-1])
    assert run.trajectory["speed_mps"][25:] == pytest.approx(20.0, abs=1e-6)
    assert run.metrics["collision"] is False


def test_a_cut_out_reveals_the_next_car(idm, models, config):
    out = {"kind": "cut_out", "time_s": 10.0, "gap_m": 80.0, "speed_mps": 12.0}
    traj = run_scenario(idm, scenario([out]), models, config).trajectory
    assert traj["gap_m"][10] == pytest.approx(80.0)
    assert traj["front_speed_mps"][10] == pytest.approx(12.0)


def test_a_brake_event_stops_the_front_car_at_its_deceleration(idm, models, config):
    brake = {"kind": "brake", "time_s": 10.0, "decel_mps2": 2.5}
    run = run_scenario(idm, scenario([brake], gap=80.0), models, config)
    vf = run.trajectory["front_speed_mps"]
    assert vf[10:19] == pytest.approx(20.0 - 2.5 * np.arange(9))
    assert vf[18:] == pytest.approx(0.0)
    assert run.metrics["collision"] is False
    assert run.metrics["avoidable"] is True


def test_a_brake_to_a_speed_holds_it(idm, models, config):
    brake = {"kind": "brake", "time_s": 5.0, "decel_mps2": 3.0, "to_speed_mps": 11.0}
    vf = run_scenario(idm, scenario([brake]), models, config).trajectory["front_speed_mps"]
    assert vf[5:9] == pytest.approx([20.0, 17.0, 14.0, 11.0])
    assert vf[9:] == pytest.approx(11.0)


def test_a_dropout_is_not_seen_by_a_python_policy_and_counts_as_no_target(models, config):
    policy = Scripted(models)
    drop = {"kind": "dropout", "time_s": 10.0, "duration_s": 3.0}
    run = run_scenario(policy, scenario([drop]), models, config)
    assert run.metrics["time_without_target_s"] == pytest.approx(3.0)
    assert not {10.0, 11.0, 12.0} & set(policy.calls) and 13.0 in policy.calls
    valid = run.trajectory["target_valid"]
    assert not valid[10:13].any() and valid[13:].all()


class ValidityProbe:
    """A controller that takes the validity flag (as the exported C step does)."""

    name = "probe"

    def __init__(self, models):
        self.inner, self.flags = Scripted(models), []

    def reset(self):
        self.flags = []

    def act_measured(self, obs, valid):
        self.flags.append(valid)
        return self.inner.act(obs)


def test_a_controller_that_takes_the_flag_is_told_the_target_is_not_valid(models, config):
    probe = ValidityProbe(models)
    drop = {"kind": "dropout", "time_s": 10.0, "duration_s": 2.0}
    run_scenario(probe, scenario([drop], duration=20.0), models, config)
    assert probe.flags[9:13] == [True, False, False, True]


def test_c_step_policy_passes_the_flag():
    seen = []

    class Step:
        def reset(self):
            pass

        def step(self, gap, v, vf, valid):
            seen.append(valid)
            return 1.0, 0.0, 0

    policy = CStepPolicy("dp1", Step())
    from ecoacc_codegen.simulation.policy import Observation

    policy.act_measured(Observation(0.0, 10.0, 5.0, 5.0), False)
    policy.act(Observation(0.0, 10.0, 5.0, 5.0))
    assert seen == [0, 1]


# --- the measurement model and the delays ----------------------------------------


def test_noise_is_seeded_reproducible_and_of_its_std(idm, models, config):
    noisy = scenario(duration=600.0, noise={"seed": 7})
    a = run_scenario(idm, noisy, models, config).trajectory
    b = run_scenario(idm, noisy, models, config).trajectory
    other = run_scenario(idm, scenario(duration=600.0, noise={"seed": 8}), models, config)
    assert np.array_equal(a["measured_gap_m"], b["measured_gap_m"])
    assert not np.array_equal(a["measured_gap_m"], other.trajectory["measured_gap_m"])
    error = a["measured_gap_m"] - a["gap_m"]
    assert np.std(error) == pytest.approx(RADAR_GAP_STD_M, rel=0.15)


def test_a_bias_shifts_the_measurement(idm, models, config):
    biased = scenario(noise={"gap_std_m": 0.0, "front_speed_std_mps": 0.0, "gap_bias_m": 3.0})
    traj = run_scenario(idm, biased, models, config).trajectory
    assert traj["measured_gap_m"] - traj["gap_m"] == pytest.approx(3.0)


def test_a_measurement_delay_shows_the_gap_whole_steps_late(idm, models, config):
    cut = {"kind": "cut_in", "time_s": 10.0, "gap_m": 15.0, "speed_mps": 18.0}
    traj = run_scenario(idm, scenario([cut], measurement_delay_s=2.0), models, config).trajectory
    assert traj["measured_gap_m"][12:] == pytest.approx(traj["gap_m"][10:-2])
    assert traj["measured_gap_m"][11] > 30.0


@pytest.mark.parametrize("delay_steps", [0, 1, 3])
def test_an_actuator_delay_shifts_the_response_by_whole_steps(delay_steps, models, config):
    run = run_scenario(
        Scripted(models, brake_at_s=10.0),
        scenario(actuator_delay_s=float(delay_steps)),
        models,
        config,
    )
    falling = np.flatnonzero(np.diff(run.trajectory["speed_mps"]) < -0.1)
    assert falling[0] == 10 + delay_steps


# --- avoidability ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("kmh", "ttc"), [(10, 0.48), (20, 0.71), (30, 0.94), (40, 1.18), (50, 1.41), (60, 1.64)]
)
def test_the_eu_table_is_met_at_its_points(kmh, ttc):
    assert smallest_avoidable_ttc_s(kmh / 3.6) == pytest.approx(ttc)


def test_the_eu_table_is_interpolated_extrapolated_below_and_unknown_above():
    assert smallest_avoidable_ttc_s(15 / 3.6) == pytest.approx(0.595)
    assert smallest_avoidable_ttc_s(5 / 3.6) == pytest.approx(0.48 - 0.115)
    assert smallest_avoidable_ttc_s(61 / 3.6) is None


def test_cut_in_avoidability_follows_the_table():
    closing = 30 / 3.6  # table: 0.94 s
    assert cut_in_avoidable(0.95 * closing, 20.0, 20.0 - closing) is True
    assert cut_in_avoidable(0.93 * closing, 20.0, 20.0 - closing) is False
    assert cut_in_avoidable(1.0, 10.0, 12.0) is True  # not closing in
    assert cut_in_avoidable(100.0, 30.0, 0.0) is None  # 108 km/h faster


def test_brake_avoidability_from_the_physics():
    # both at 20 m/s, the front car at 6 m/s², the host at 8 m/s²: the host stops shorter
    assert brake_avoidable(1.0, 20.0, 20.0, 6.0, 0.0, 8.0) is True
    # host stops in 20²/(2*4) = 50 m, the front car in 20²/(2*8) = 25 m: needs a gap > 25 m
    assert brake_avoidable(24.0, 20.0, 20.0, 8.0, 0.0, 4.0) is False
    assert brake_avoidable(26.0, 20.0, 20.0, 8.0, 0.0, 4.0) is True
    # braking to 10 m/s only: the host reaches 10 m/s first and never closes in
    assert brake_avoidable(0.5, 20.0, 20.0, 3.0, 10.0, 6.0) is True
    assert combine_verdicts([True, None]) is None and combine_verdicts([None, False]) is False
    assert combine_verdicts([]) is True


def test_a_gap_read_long_beyond_the_kept_margin_makes_a_stop_unavoidable(idm, models):
    stop = [{"kind": "brake", "time_s": 5.0, "decel_mps2": 2.5}]
    road = load_config("builtin:road")  # the check stops d0 + 0.5 m error bound behind
    for bias_m, verdict in ((0.0, True), (2.0, True), (2.5, False), (3.0, False)):
        biased = scenario(stop, noise={"gap_std_m": 0.0, "gap_bias_m": bias_m})
        run = run_scenario(idm, biased, models, road)
        assert run.metrics["avoidable"] is verdict, bias_m
    # no stop: the same bias leaves every event avoidable
    cruise = scenario(noise={"gap_std_m": 0.0, "gap_bias_m": 3.0})
    assert run_scenario(idm, cruise, models, road).metrics["avoidable"] is True
    assert standstill_margin_holds(0.0, 0.0) and not standstill_margin_holds(0.1, 0.0)
    paper = Config()  # d0 = 0: the check's stop leaves 0.5 m error bound + 0.75 m slack
    biased = scenario(stop, noise={"gap_std_m": 0.0, "gap_bias_m": 1.5})
    assert run_scenario(idm, biased, models, paper).metrics["avoidable"] is False


def test_the_suite_tells_the_safety_check_a_scenarios_delays():
    delayed = scenario(measurement_delay_s=1.0, actuator_delay_s=2.0)
    c = constraints_knowing_delays(Config().constraints, delayed)
    assert (c.safety_measurement_delay_s, c.safety_actuator_delay_s) == (1.0, 2.0)
    assert constraints_knowing_delays(Config().constraints, scenario()) == Config().constraints
    off = config_from_mapping({"constraints": {"safety_front_decel_mps2": 0.0}})
    # no check: nothing to tell
    assert constraints_knowing_delays(off.constraints, delayed) == off.constraints


def test_a_known_delay_keeps_the_host_off_the_stopping_car(models):
    """The stop test with a 1 s measurement delay on the road profile: the check that knows
    the delay keeps IDM clear; told nothing, it runs into the car."""
    road = load_config("builtin:road")
    stop = scenario(
        [{"kind": "brake", "time_s": 10.0, "decel_mps2": 2.5}], gap=40.0, measurement_delay_s=1.0
    )
    runs = {}
    told = constraints_knowing_delays(road.constraints, stop)
    for name, layer in (("told", told), ("untold", road.constraints)):
        idm = IdmPolicy(road.idm, models, 1.0)
        policy = with_comfort_limits(idm, models, layer, 1.0)
        runs[name] = run_scenario(policy, stop, models, road).metrics
    assert not runs["told"]["collision"] and runs["untold"]["collision"]


def test_an_unavoidable_cut_in_is_marked_so_from_the_physics(idm, models, config):
    path = next(p for p in shipped_scenarios() if p.stem == "cut_in_mid_unavoidable")
    run = run_scenario(idm, load_scenario(path), models, config)
    assert run.metrics["avoidable"] is False  # whatever the run did


# --- the commands ----------------------------------------------------------------


def test_the_suite_command_writes_its_table(tmp_path, capsys):
    picks = [
        p for p in shipped_scenarios() if p.stem in ("cut_in_mid_unavoidable", "cut_out_low_none")
    ]
    out = tmp_path / "out"
    argv = ["scenario", "suite", "--policy", "idm", "--scenarios", ",".join(map(str, picks))]
    assert main([*argv, "--out", str(out), "-q"]) == 0
    table = (out / "scenarios.md").read_text()
    assert "| cut_in_mid_unavoidable | idm |" in table and "| cut_out_low_none | idm |" in table
    runs = json.loads((out / "scenarios.json").read_text())["runs"]
    assert {r["scenario"] for r in runs} == {p.stem for p in picks}
    assert next(r for r in runs if r["scenario"] == "cut_out_low_none")[
        "time_without_target_s"
    ] == pytest.approx(30.0)
    assert "| scenario | policy |" in capsys.readouterr().out


def test_the_run_command_prints_json(capsys, write_file):
    path = write_file(
        "[trace]\nspeed_mps = 15\nduration_s = 20\n\n[[event]]\nkind = 'brake'\n"
        "time_s = 5\ndecel_mps2 = 2.5\n",
        "stop.toml",
    )
    assert main(["scenario", "run", str(path), "--policy", "idm", "--json", "-q"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["scenario"] == "stop" and rows[0]["avoidable"] is True


def test_a_bad_scenario_file_fails_the_command_with_one_line(capsys, write_file):
    path = write_file("cycle = 'hwfet'\nfoo = 1\n", "bad.toml")
    assert main(["scenario", "run", str(path)]) == 2
    assert "unknown key 'foo'" in capsys.readouterr().err


def test_a_shipped_scenario_is_named_by_its_stem_and_an_unknown_name_is_one_line(capsys):
    assert main(["scenario", "run", "dropout_mid_cruise", "--policy", "idm", "--json", "-q"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["scenario"] == "dropout_mid_cruise" and rows[0]["time_without_target_s"] == 3
    for name, problem in (
        ("cut_in_nowhere", "unknown scenario 'cut_in_nowhere': no such file, and no shipped"),
        ("missing/x.toml", "missing/x.toml: cannot read scenario file"),
    ):
        assert main(["scenario", "run", name]) == 2
        err = capsys.readouterr().err
        assert problem in err and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_the_exported_c_runs_beside_python_and_takes_the_validity_flag(tmp_path, capsys):
    from pathlib import Path

    generated = Path(__file__).resolve().parents[1] / "generated"
    pick = next(p for p in shipped_scenarios() if p.stem == "dropout_high_long")
    argv = ["scenario", "run", str(pick), "--policy", "dqn", "--c-export", str(generated)]
    assert main([*argv, "--json", "-q", "--artifacts", str(tmp_path / "artifacts")]) == 0
    rows = {r["runner"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {"python", "c"}
    assert rows["c"]["time_without_target_s"] == pytest.approx(10.0)
    # told the target is not valid, the C holds the speed as the runner does for Python: no
    # braking at the 2 m/s² fallback (docs/export.md)
    assert rows["c"]["max_decel_mps2"] < 1.5 and rows["python"]["max_decel_mps2"] < 1.5


def test_the_noise_table_pairs_each_exact_cycle_with_its_noisy_run():
    def run(name, policy, km_per_kwh, capped=0, ttc=None):
        metrics = {"km_per_kWh": km_per_kwh, "collision": False, "min_ttc_s": ttc}
        metrics["safety_interventions"] = capped
        return ScenarioRun(name, policy, "python", {}, metrics)

    runs = [
        run("cycle_us06", "dp1", 7.5),
        run("noise_radar_us06", "dp1", 7.4, capped=2, ttc=3.25),
        run("cut_in_mid_close", "dp1", 9.0),
    ]
    lines = noise_cost_table(runs).splitlines()
    assert lines[0].startswith("| controller | us06 exact / noisy [km/kWh] | collisions")
    assert lines[2] == "| dp1 | 7.500 / 7.400 | 0 | 3.2 | 2 |"
    assert noise_cost_table(runs[1:]) is None  # no exact run to pair with
