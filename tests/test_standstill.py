"""Standing still costs nothing: the front row's energy against an independent plant sum,
and a zero command at rest in the simulator, the RL environment and the HiL plant."""

from __future__ import annotations

import csv
import itertools
from importlib import resources

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from ecoacc_codegen.config import Config
from ecoacc_codegen.cycles import DriveCycle
from ecoacc_codegen.hil.runner import hil_plant_config
from ecoacc_codegen.model import build_models
from ecoacc_codegen.rl.env import EcoAccEnv
from ecoacc_codegen.simulation.policy import MotorBrake, NetForce
from ecoacc_codegen.simulation.simulator import simulate, simulate_front
from ecoacc_codegen.simulation.vehicle_step import step_vehicle_substeps

RPM = 2.0 * np.pi / 60.0


@pytest.fixture(scope="module")
def config():
    return Config()


@pytest.fixture(scope="module")
def models(config):
    return build_models(config)


def stop_and_go(rest_s: float = 100.0) -> DriveCycle:
    """Long rests around one gentle trip (10 s ramps to 10 m/s, 50 s cruise)."""
    knots_t = np.array([0.0, 10.0, 60.0, 70.0]) + rest_s
    t = np.arange(0.0, knots_t[-1] + rest_s + 1.0)
    v = np.interp(t, knots_t, [0.0, 10.0, 10.0, 0.0])
    return DriveCycle("stop_and_go", t, v, "test")


def independent_plant_energy_J(cycle: DriveCycle, models, config) -> float:
    """The trace driven exactly, charged step by step from the ADVISOR CSV itself.

    Mean-speed rule for the force, the closed-form optimal split for braking,
    ADVISOR's loss table ``(1/eta - 1)|T w|`` (placeholders copied from their
    neighbours), bilinear in (w, |T|), ``P = T w + L``; at rest nothing is charged.
    """
    veh, dt = config.vehicle, config.simulation.time_step_s
    path = resources.files("ecoacc_codegen") / "data" / "motors" / "mc_ac75_efficiency.csv"
    with path.open() as handle:
        rows = np.array([[float(x) for x in r] for r in list(csv.reader(handle))[1:]])
    w_axis, t_axis = np.unique(rows[:, 0]) * RPM, np.unique(np.abs(rows[:, 1]))
    eff = np.zeros((w_axis.size, t_axis.size))
    eff[np.searchsorted(w_axis, rows[:, 0] * RPM), np.searchsorted(t_axis, abs(rows[:, 1]))] = rows[
        :, 2
    ]
    w, t = np.meshgrid(w_axis, t_axis, indexing="ij")
    with np.errstate(divide="ignore", invalid="ignore"):
        loss = (1.0 / eff - 1.0) * t * w
    loss[:, 0], loss[0, :] = loss[:, 1], loss[1, :]
    table = RegularGridInterpolator((w_axis, t_axis), loss)
    c = models.controller.coeffs
    total = 0.0
    v = cycle.resample(dt).speed_mps
    for v0, v1 in itertools.pairwise(v):
        if v0 == 0.0 and v1 == 0.0:
            continue
        mean = 0.5 * (v0 + v1)
        grade = (
            veh.mass_kg
            * veh.gravity_mps2
            * (np.sin(veh.slope_rad) + veh.rolling_resistance * np.cos(veh.slope_rad))
        )
        aero = 0.5 * veh.air_density_kgpm3 * veh.drag_coefficient * veh.frontal_area_m2
        force = veh.mass_kg * (v1 - v0) / dt + aero * mean**2 + grade
        motor = force
        if force < 0.0:
            vertex = -(c[3] + c[5] * mean**2) / (2.0 * c[4])
            low = max(force, float(models.controller.force_min_N(mean)))
            motor = min(max(vertex, low), 0.0)
        omega = mean * veh.gear_ratio / veh.wheel_radius_m
        torque = motor * veh.wheel_radius_m / veh.gear_ratio
        total += (torque * omega + float(table([[omega, abs(torque)]])[0])) * dt
    return total


def test_front_energy_on_a_cycle_with_long_stops_is_the_plant_sum_over_the_trace(models, config):
    cycle = stop_and_go()
    run = simulate_front(cycle, models, config)
    energy_J = float(np.sum(run.trajectory["plant_energy_J"]))
    assert energy_J == pytest.approx(independent_plant_energy_J(cycle, models, config), rel=1e-9)
    assert run.metrics["trace_deficit_steps"] == 0


def test_the_rests_around_a_trip_cost_the_front_vehicle_nothing(models, config):
    with_rests = simulate_front(stop_and_go(100.0), models, config).metrics["energy_kWh"]
    without = simulate_front(stop_and_go(0.0), models, config).metrics["energy_kWh"]
    assert with_rests == pytest.approx(without, rel=1e-12)


@pytest.mark.parametrize("substeps", [1, 10])
@pytest.mark.parametrize("brake_N", [0.0, 800.0])
def test_a_car_at_rest_without_motor_torque_draws_nothing(models, config, substeps, brake_N):
    step = step_vehicle_substeps(models, 0.0, 0.0, brake_N, 0.1, 40.0, substeps)
    assert step.speed_next_mps == 0.0
    assert step.plant_energy_J == 0.0 and step.model_energy_J == 0.0


class _Hold:
    name = "hold"

    def __init__(self, action):
        self.action = action

    def reset(self):
        pass

    def act(self, obs):
        return self.action


@pytest.mark.parametrize("action", [MotorBrake(0.0, 0.0), NetForce(0.0), NetForce(-500.0)])
@pytest.mark.parametrize("plant", ["simulator", "hil"])
def test_a_host_held_at_rest_behind_a_parked_car_draws_nothing(models, config, action, plant):
    """A braking net force at rest goes to the friction brake (regeneration at 0 m/s
    would recover nothing and draw the motor's stall losses)."""
    parked = DriveCycle("parked", np.arange(0.0, 31.0), np.zeros(31), "test")
    sim_config = hil_plant_config(config) if plant == "hil" else config
    run = simulate(_Hold(action), parked, models, sim_config)
    assert np.all(run.trajectory["speed_mps"] == 0.0)
    assert run.metrics["energy_kWh"] == 0.0


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_the_rl_environment_charges_nothing_for_a_zero_command_at_rest(config, models, kind):
    env = EcoAccEnv(config, cycles=["us06"], action_kind=kind, models=models)
    env.reset(seed=0, options={"cycle": "us06", "exploring_start": False, "trip": False})
    assert env.speed_mps == 0.0
    zero = np.zeros(2, np.float32) if kind == "continuous" else env.decoder.levels_N.index(0.0)
    _, reward, *_, info = env.step(zero)
    assert info["plant_energy_J"] == 0.0 and info["distance_m"] == 0.0
    assert reward == pytest.approx(env._reward(0.0, True, False))
