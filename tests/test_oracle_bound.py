"""The oracle priced by the plant's motor map ([oracle] energy = "plant")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ecoacc_codegen.config import config_from_mapping, load_config
from ecoacc_codegen.dp.moves import step_cost
from ecoacc_codegen.dp.oracle import oracle_step_cost
from ecoacc_codegen.errors import ConfigError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate

ROAD = load_config("builtin:road")


@pytest.fixture(scope="module")
def models():
    return build_models(ROAD)


def _priced(config, energy: str):
    return config.replace(oracle=dataclasses.replace(config.oracle, energy=energy))


def test_the_plant_priced_move_costs_the_plants_battery_energy(models):
    v = np.array([0.0, 0.0, 0.5, 10.0, 20.0])
    v_next = np.array([0.0, 1.0, 0.5, 11.0, 19.0])
    dt = ROAD.simulation.time_step_s
    model = step_cost(models, v, v_next, dt, ROAD.constraints)
    assert np.array_equal(oracle_step_cost(models, ROAD, v, v_next).cost_J, model.cost_J)
    plant = oracle_step_cost(models, _priced(ROAD, "plant"), v, v_next)
    power_W = models.plant.electric_power_W(0.5 * (v + v_next), model.motor_force_N)
    assert plant.cost_J[0] == 0.0  # standing still: nothing charged
    np.testing.assert_allclose(plant.cost_J[1:], power_W[1:] * dt)
    # the paper's model prices a creep at a fraction of what the motor map charges
    assert plant.cost_J[2] > 5.0 * model.cost_J[2]


def test_an_unknown_oracle_energy_is_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"energy.*must be one of controller, plant"):
        config_from_mapping({"oracle": {"energy": "battery"}})


@pytest.mark.slow
def test_the_plant_priced_oracle_does_not_creep_to_the_parked_car(models, tmp_path):
    """On the recorded trip (road profile, coarse oracle grid, trip protocol) the oracle
    priced by the controller model creeps up to the parked car at its grid's slowest speed,
    which the plant charges at a low efficiency, and ends below DP-I's km/kWh; priced by
    the plant it does not creep, and bounds what it did."""
    coarse = ROAD.replace(
        oracle=dataclasses.replace(ROAD.oracle, gap_step_m=5.0, speed_step_mps=1.0)
    )
    runs = {}
    for energy in ("controller", "plant"):
        result = evaluate(
            ["oracle"], ["tsdc42648"], ["trip"], _priced(coarse, energy), models, False, tmp_path
        )
        (runs[energy],), (row,) = result.runs, result.rows
        assert row["collisions"] == 0 and row["gap_violations"] == 0, energy
        assert row["margin_violations"] == 0 and row["comfort_violations"] == 0, energy
        assert row["trip_completed"], energy
        runs[energy] = (runs[energy], row)

    def creep_steps(run) -> int:
        v = np.asarray(run.trajectory["speed_mps"])
        return int(((v > 0.01) & (v <= 1.0)).sum())

    (model_run, model_row), (plant_run, plant_row) = runs["controller"], runs["plant"]
    assert creep_steps(model_run) >= 50 and creep_steps(plant_run) <= 10
    assert plant_row["km_per_kWh"] > 1.05 * model_row["km_per_kWh"]
