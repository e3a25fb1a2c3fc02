"""Moves priced by the plant's motor map: ``[oracle] energy`` and ``[dp] energy``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ecoacc_codegen.adp.artifact import adp_model_path
from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.dp.moves import grid_moves, priced_step_cost, step_cost
from ecoacc_codegen.dp.oracle import oracle_step_cost
from ecoacc_codegen.dp.table import inputs_hash, table_grids, training_chain, training_cycles
from ecoacc_codegen.errors import ConfigError, EcoAccError
from ecoacc_codegen.export.exporter import check_front_model
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate

ROAD = load_config("builtin:road")
PLANT_DP = config_from_mapping({"dp": {"energy": "plant"}})


@pytest.fixture(scope="module")
def models():
    return build_models(ROAD)


def _oracle_priced(config: Config, energy: str) -> Config:
    return config.replace(oracle=dataclasses.replace(config.oracle, energy=energy))


def test_a_plant_priced_move_costs_the_plants_battery_energy(models):
    v = np.array([0.0, 0.0, 0.5, 10.0, 20.0])
    v_next = np.array([0.0, 1.0, 0.5, 11.0, 19.0])
    dt, c = ROAD.simulation.time_step_s, ROAD.constraints
    model = step_cost(models, v, v_next, dt, c)
    assert np.array_equal(priced_step_cost(models, v, v_next, dt, c).cost_J, model.cost_J)
    plant = priced_step_cost(models, v, v_next, dt, c, "plant")
    power_W = models.plant.electric_power_W(0.5 * (v + v_next), model.motor_force_N)
    assert plant.cost_J[0] == 0.0  # standing still: nothing charged
    np.testing.assert_allclose(plant.cost_J[1:], power_W[1:] * dt)
    # the paper's model prices a creep at a fraction of what the motor map charges
    assert plant.cost_J[2] > 5.0 * model.cost_J[2]
    # the oracle follows [oracle] energy, the DP's grid moves [dp] energy
    priced = oracle_step_cost(models, _oracle_priced(ROAD, "plant"), v, v_next)
    assert np.array_equal(priced.cost_J, plant.cost_J)
    model_priced = _oracle_priced(ROAD, "controller")
    assert np.array_equal(oracle_step_cost(models, model_priced, v, v_next).cost_J, model.cost_J)
    _, speed = table_grids(ROAD)
    moves = grid_moves(models, speed, dt, c, True, "plant")
    again = priced_step_cost(models, speed.points[:, None], moves.next_speed_mps, dt, c, "plant")
    assert np.array_equal(moves.cost_J[moves.feasible], again.cost_J[moves.feasible])


@pytest.mark.parametrize("section", ["oracle", "dp"])
def test_an_unknown_energy_is_refused_in_one_line(section):
    with pytest.raises(ConfigError, match=r"energy.*must be one of controller, plant"):
        config_from_mapping({section: {"energy": "battery"}})


def test_the_table_key_follows_dp_energy_and_not_at_its_default(models):
    chain = training_chain(Config(), training_cycles(Config()))
    default = inputs_hash(Config(), models, chain)
    assert inputs_hash(config_from_mapping({"dp": {"energy": "controller"}}), models, chain) == (
        default
    )
    assert inputs_hash(PLANT_DP, models, chain) != default


def test_the_export_and_adp_refuse_a_plant_priced_table(models, tmp_path):
    with pytest.raises(EcoAccError, match="dp1, dp2: the exported C prices moves"):
        check_front_model(PLANT_DP, ["idm", "dp1", "dp2"])
    check_front_model(PLANT_DP, ["idm", "dqn"])  # no table look-ahead: nothing to refuse
    with pytest.raises(EcoAccError, match=r"adp: .*\[dp\] energy = 'plant'"):
        adp_model_path(PLANT_DP, models, ["hwfet"], tmp_path)
    assert not any(tmp_path.iterdir()), "refused before any work"


@pytest.mark.slow
def test_the_plant_priced_oracle_does_not_creep_to_the_parked_car(models, tmp_path):
    """On the recorded trip (road profile, coarse oracle grid, trip protocol) the oracle
    priced by the controller model creeps up to the parked car at its grid's slowest speed,
    which the plant charges at a low efficiency; priced by the plant it does not creep, and
    it ends above what it did."""
    coarse = ROAD.replace(
        oracle=dataclasses.replace(ROAD.oracle, gap_step_m=5.0, speed_step_mps=1.0)
    )
    runs = {}
    for energy in ("controller", "plant"):
        config = _oracle_priced(coarse, energy)
        result = evaluate(["oracle"], ["tsdc42648"], ["trip"], config, models, False, tmp_path)
        (run,), (row,) = result.runs, result.rows
        assert row["collisions"] == 0 and row["gap_violations"] == 0, energy
        assert row["margin_violations"] == 0 and row["comfort_violations"] == 0, energy
        assert row["trip_completed"], energy
        runs[energy] = (run, row)

    def creep_steps(run) -> int:
        v = np.asarray(run.trajectory["speed_mps"])
        return int(((v > 0.01) & (v <= 1.0)).sum())

    (model_run, model_row), (plant_run, plant_row) = runs["controller"], runs["plant"]
    assert creep_steps(model_run) >= 50 and creep_steps(plant_run) <= 10
    assert plant_row["km_per_kWh"] > 1.05 * model_row["km_per_kWh"]


@pytest.mark.slow
def test_a_plant_priced_table_drives_the_stop_and_go_trace_better(tmp_path):
    """The default car and grid, trip protocol: DP-I on a table (and candidates) priced by
    the plant drives the synthetic stop-and-go trace on clearly less battery energy per km
    than DP-I priced by the controller model, and as safely."""
    rows = {}
    for energy in ("controller", "plant"):
        config = config_from_mapping({"dp": {"energy": energy}})
        result = evaluate(["dp1"], ["stopgo"], ["trip"], config, None, False, tmp_path)
        (rows[energy],) = result.rows
        assert rows[energy]["collisions"] == 0 and rows[energy]["gap_violations"] == 0
    assert rows["plant"]["km_per_kWh"] > 1.05 * rows["controller"]["km_per_kWh"]
