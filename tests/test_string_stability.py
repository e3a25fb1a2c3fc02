"""The column simulation, the string-stability measure and ``ecoacc study string-stability``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.cycles import DriveCycle
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.simulation.column import simulate_column
from ecoacc_codegen.simulation.policy import IdmPolicy, Observation
from ecoacc_codegen.simulation.simulator import simulate
from ecoacc_codegen.studies import string_stability as ss

GENERATED = Path(__file__).resolve().parents[1] / "generated"


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


class Recording:
    """A policy that records what it observes and drives as IDM."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.seen = inner, inner.name, []

    def reset(self) -> None:
        self.seen.clear()
        self.inner.reset()

    def act(self, obs: Observation):
        self.seen.append(obs)
        return self.inner.act(obs)


def _idm(config: Config, models) -> IdmPolicy:
    return IdmPolicy(config.idm, models, config.simulation.time_step_s)


def _short_dip() -> ss.Dip:
    return ss.Dip(speed_mps=15.0, settle_s=40.0, down_s=5.0, hold_s=3.0, up_s=5.0, recover_s=30.0)


def test_first_host_drives_the_simulators_run(models):
    config = config_from_mapping({"simulation": {"initial_speed_mps": 3.0, "initial_gap_m": 40.0}})
    t = np.arange(0.0, 120.0)
    cycle = DriveCycle("wave", t, 10.0 + 5.0 * np.sin(t / 9.0), "test")
    column = simulate_column(
        [_idm(config, models) for _ in range(3)], cycle, models, config, 40.0, 3.0
    )
    alone = simulate(_idm(config, models), cycle, models, config).trajectory
    assert np.array_equal(column.speed_mps[1], alone["speed_mps"])
    assert np.array_equal(column.gap_m[0], alone["gap_m"])
    assert np.array_equal(column.speed_mps[0], alone["front_speed_mps"])


def test_each_host_sees_the_car_ahead(models):
    config = Config()
    hosts = [Recording(_idm(config, models)) for _ in range(4)]
    run = simulate_column(hosts, _short_dip().cycle(), models, config, [30.0, 40.0, 50.0, 60.0])
    assert run.cars == 4 and run.speed_mps.shape[0] == 5
    assert run.gap_m[:, 0].tolist() == [30.0, 40.0, 50.0, 60.0]
    for i, host in enumerate(hosts, start=1):
        seen = host.seen
        assert len(seen) == run.time_s.size - 1
        front = np.array([o.front_speed_mps for o in seen])
        own = np.array([o.speed_mps for o in seen])
        gap = np.array([o.gap_m for o in seen])
        assert np.array_equal(front, run.speed_mps[i - 1, :-1])  # car i-1's speed
        assert np.array_equal(own, run.speed_mps[i, :-1])
        np.testing.assert_allclose(gap, np.diff(-run.position_m[[i - 1, i], :-1], axis=0)[0])
    assert np.all(np.diff(run.position_m, axis=0) < 0.0)  # every car behind the one ahead
    assert run.collision_samples().tolist() == [0, 0, 0, 0]
    assert np.all(run.plant_energy_J > 0.0)


def test_a_column_rejects_bad_gaps(models):
    with pytest.raises(EcoAccError, match="initial gaps"):
        simulate_column([_idm(Config(), models)], _short_dip().cycle(), models, Config(), 0.0)


def test_dip_shape():
    dip = ss.Dip(speed_mps=20.0, dip_mps=2.0, settle_s=10.0, down_s=4.0, hold_s=2.0, up_s=4.0)
    t = np.array([0.0, 10.0, 12.0, 14.0, 15.0, 16.0, 18.0, 20.0, 30.0])
    np.testing.assert_allclose(
        dip.speed_at(t), [20.0, 20.0, 19.0, 18.0, 18.0, 18.0, 19.0, 20.0, 20.0], atol=1e-12
    )
    cycle = dip.cycle()
    assert cycle.duration_s == pytest.approx(dip.duration_s)
    assert np.max(np.abs(np.diff(cycle.speed_mps))) < 0.1  # smooth: no step
    with pytest.raises(EcoAccError, match="dip"):
        ss.Dip(speed_mps=2.0, dip_mps=3.0)


def test_gains_of_a_known_amplification():
    t = np.arange(0.0, 100.0)
    bump = np.exp(-(((t - 60.0) / 5.0) ** 2))
    for ratio, stable in ((1.25, False), (0.8, True)):
        speeds = np.array([20.0 - 2.0 * ratio**i * bump for i in range(5)])
        speeds[:, :40] += 0.5  # before the window: not counted
        peaks = ss.peak_deviations_mps(t, speeds, 20.0, 40.0)
        np.testing.assert_allclose(peaks, 2.0 * ratio ** np.arange(5), rtol=1e-9)
        gains = ss.string_gains(peaks)
        np.testing.assert_allclose(gains, ratio, rtol=1e-9)
        assert ss.is_string_stable(gains) is stable
    # a column still falling back: measured against its undisturbed run, the drift drops out
    drift = 20.0 - 0.05 * np.arange(5)[:, None] * t[None, :] / 10.0
    speeds = drift - 2.0 * 0.9 ** np.arange(5)[:, None] * bump[None, :]
    peaks = ss.peak_deviations_mps(t, speeds, drift, 40.0)
    np.testing.assert_allclose(ss.string_gains(peaks), 0.9, rtol=1e-9)
    assert ss.string_gains([1.0, 0.0, 0.0, 1.0]).tolist() == [0.0, 0.0, np.inf]
    assert ss.is_string_stable([1.0, 1.0 + 1e-14, 0.5])  # equal peaks and their round-off
    assert not ss.is_string_stable([0.9, 1.00001])


def test_idm_column_result(models):
    config = Config()
    dip = ss.Dip(speed_mps=15.0, settle_s=200.0, down_s=5.0, hold_s=3.0, up_s=5.0, recover_s=40.0)
    setup = ss.StudySetup(dip, cars=3, initial_gap_m=30.0)
    hosts = [_idm(config, models) for _ in range(3)]
    result = ss.measure(hosts, setup, config, models, "python")
    assert result.peaks_mps[0] == pytest.approx(setup.dip.dip_mps)
    # settled before the dip: against the undisturbed column = against the cruise speed
    assert max(result.settle_deviation_mps) < 1e-4
    run = ss.run_column(hosts, setup, config, models)
    cruise = ss.peak_deviations_mps(run.time_s, run.speed_mps, 15.0, setup.dip.start_s)
    np.testing.assert_allclose(result.peaks_mps, cruise, atol=1e-4)
    assert len(result.gains) == 3 and len(result.peaks_mps) == 4
    assert result.overall_gain == pytest.approx(np.prod(result.gains))
    assert result.collisions == [0, 0, 0]


def test_oracle_and_unknown_policies_are_refused(models):
    cycle = _short_dip().cycle()
    for name in ("oracle", "front", "nope"):
        with pytest.raises(EcoAccError, match="unknown policy"):
            ss.available_policies([name], Config(), models, cycle, Path("artifacts"))


@pytest.mark.slow  # imports torch and SB3
def test_a_missing_learned_model_is_left_out(models, tmp_path):
    config = config_from_mapping({"rl": {"seed": 12345}})  # no shipped model for this seed
    kept, notes = ss.available_policies(
        ["idm", "dqn"], config, models, _short_dip().cycle(), tmp_path
    )
    assert kept == ["idm"]
    assert len(notes) == 1 and notes[0].startswith("dqn: left out")


def test_cli_writes_the_study(tmp_path, capsys):
    out = tmp_path / "ss"
    argv = ["study", "string-stability", "--policy", "idm", "--cars", "3", "--settle-s", "40"]
    argv += ["--recover-s", "30", "--speed-mps", "15", "--out", str(out), "-q"]
    assert main(argv) == 0
    data = json.loads((out / "string_stability.json").read_text())
    (row,) = data["results"]
    assert row["policy"] == "idm" and len(row["gains"]) == 3
    assert data["setup"]["dip"]["dip_mps"] == pytest.approx(10.0 / 3.6)
    assert (out / "string_stability.png").stat().st_size > 0
    assert "| idm |" in capsys.readouterr().out


@pytest.mark.slow
def test_exported_c_column_agrees_with_python(models, tmp_path):
    setup = ss.StudySetup(_short_dip(), cars=3, initial_gap_m=40.0)
    outcome = ss.run_study(["dqn"], setup, Config(), tmp_path, exported=GENERATED)
    (agree,) = outcome.agreement
    assert [r.runner for r in outcome.results] == ["python", "c"]
    assert agree["max_speed_difference_mps"] < 1e-3
    assert agree["same_verdict"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--cars", "0"], "--cars must be at least 1"),
        (["--dip-kmh", "100", "--speed-mps", "20"], "dip"),
        (["--policy", "oracle"], "unknown policy 'oracle'"),
    ],
)
def test_cli_rejects_bad_input_in_one_line(args, message, tmp_path, capsys):
    argv = ["study", "string-stability", *args, "--out", str(tmp_path), "-q"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not (tmp_path / "string_stability.json").exists()


@pytest.mark.slow
def test_dp_columns_on_a_coarse_table(tmp_path):
    config = config_from_mapping(
        {
            "dp": {
                "gap_step_m": 40.0,
                "speed_step_mps": 2.0,
                "discount": 0.99,
                "tolerance_J": 50.0,
                "evaluation_sweeps": 15,
            }
        }
    )
    setup = ss.StudySetup(_short_dip(), cars=3, initial_gap_m=60.0)
    outcome = ss.run_study(["dp1", "dp2"], setup, config, tmp_path)
    assert [r.policy for r in outcome.results] == ["dp1", "dp2"]
    for result in outcome.results:
        assert result.collisions == [0, 0, 0]
        assert result.peaks_mps[0] > 0.0 and len(result.gains) == 3
        assert result.string_stable == all(g <= 1.0 for g in result.gains)
    # the shipped export codes the default table, not this one: one clear error
    models = build_models(config)
    with pytest.raises(EcoAccError, match="is not this config's"):
        ss.coded_table_hosts("dp1", 3, config, models, setup.dip.cycle(), tmp_path, GENERATED)
