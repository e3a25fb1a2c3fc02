"""Plant map, controller-model fit, optimal split and the energy-consistent discretisation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ecoacc_codegen.config import Config
from ecoacc_codegen.model import build_models
from ecoacc_codegen.model import expressions as ex
from ecoacc_codegen.model.controller import rrmse
from ecoacc_codegen.model.plant import RPM_TO_RADPS
from ecoacc_codegen.simulation.vehicle_step import step_vehicle

PAPER_POWER_RRMSE = 0.1917
PAPER_LIMIT_RRMSE = 0.3000


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


def operating_points(models, n: int = 20000, seed: int = 0):
    """Random (v, F_m) across the controller model's operating range."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(1e-3, 40.0, n)
    fm = rng.uniform(-1.0, 1.0, n) * models.controller.force_max_N(v)
    return v, fm


def test_rrmse_definition():
    data = np.array([3.0, -4.0])
    assert rrmse(data, data) == 0.0
    assert rrmse(np.zeros(2), data) == pytest.approx(1.0)
    assert rrmse(data * 1.1, data) == pytest.approx(0.1)


def test_power_fit_beats_the_paper(models):
    fit = models.controller.fit
    assert fit.power_rrmse < PAPER_POWER_RRMSE
    assert fit.power_rrmse < 0.07  # measured 0.056 on MC_AC75
    assert fit.power_coeffs[4] > 0.0  # convex in F_m: the split's closed form needs it


def test_limit_fit_beats_the_paper(models):
    fit = models.controller.fit
    assert fit.limit_rrmse < PAPER_LIMIT_RRMSE
    assert fit.limit_rrmse < 0.03  # measured 0.021
    assert fit.force_bar_N == pytest.approx(271.1368 * 7.4 / 0.326, rel=1e-6)
    v = np.linspace(15.0, 40.0, 50)  # constant-power region: within 3 % of the map
    np.testing.assert_allclose(
        models.controller.force_max_N(v), models.plant.force_max_N(v), rtol=0.03
    )


def test_fitted_losses_are_never_negative(models):
    v, fm = operating_points(models)
    loss = models.controller.motor_power_W(v, fm) - fm * v
    assert loss.min() >= -1e-6
    assert models.controller.fit.min_loss_W >= -1e-6


def test_loss_table_follows_advisor_convention(models):
    motor = models.plant.motor
    w = 3000 * RPM_TO_RADPS
    i = int(np.argmin(np.abs(motor.speed_radps - w)))
    j = 4  # 108.45 N m
    t = motor.torque_Nm[j]
    eta = motor.efficiency[i, j]
    assert motor.electric_power_W(w, t) == pytest.approx(t * w / eta)
    assert motor.electric_power_W(w, -t) == pytest.approx(-t * w + (1 / eta - 1) * t * w)
    # placeholders: zero torque column and zero speed row copied from their neighbours
    assert motor.loss_at(w, 0.0) == pytest.approx(motor.loss_W[i, 1])
    assert motor.loss_at(0.0, t) == pytest.approx(motor.loss_W[1, j])
    assert motor.electric_power_W(0.0, 0.0) == 0.0  # at rest, no torque: draws nothing
    # between grid points the loss (not the efficiency) is interpolated
    w_mid = 0.5 * (motor.speed_radps[i] + motor.speed_radps[i + 1])
    expected = 0.5 * (motor.loss_W[i, j] + motor.loss_W[i + 1, j])
    assert motor.loss_at(w_mid, t) == pytest.approx(expected)


def test_loss_is_scipys_bilinear_interpolation_bit_for_bit(models):
    """The plant's own bilinear loss (numpy, and the simulator's scalar form) gives scipy's
    RegularGridInterpolator's bits, inside the map, on its nodes and clamped past its edges."""
    from scipy.interpolate import RegularGridInterpolator  # deferred: the reference only

    motor = models.plant.motor
    rng = np.random.default_rng(1)
    w = np.concatenate([rng.uniform(-10.0, 1.1 * motor.speed_radps[-1], 5000), motor.speed_radps])
    t = np.concatenate(
        [
            rng.uniform(-1.1, 1.1, 5000) * motor.torque_Nm[-1],
            np.full(w.size - 5000, motor.torque_Nm[-1]),
        ]
    )
    clamped = np.column_stack(
        [
            np.clip(w, motor.speed_radps[0], motor.speed_radps[-1]),
            np.clip(np.abs(t), motor.torque_Nm[0], motor.torque_Nm[-1]),
        ]
    )
    scipy_loss = RegularGridInterpolator((motor.speed_radps, motor.torque_Nm), motor.loss_W)(
        clamped
    )
    np.testing.assert_array_equal(motor.loss_at(w, t), scipy_loss)
    scalar = [motor.electric_power_W_scalar(a, b) for a, b in zip(w[:500], t[:500], strict=True)]
    np.testing.assert_array_equal(scalar, motor.electric_power_W(w[:500], t[:500]))


def test_numpy_and_casadi_evaluate_the_same_model(models):
    ctrl = models.controller
    fns = ctrl.casadi_functions
    v, fm = operating_points(models, n=200, seed=1)
    force = fm * 1.5
    np.testing.assert_allclose(
        np.array(fns["motor_power_W"](v, fm)).ravel(),
        ctrl.motor_power_W(v, fm),
        rtol=1e-12,
        atol=1e-9,
    )
    np.testing.assert_allclose(np.array(fns["force_max_N"](v)).ravel(), ctrl.force_max_N(v))
    motor_ca, brake_ca = fns["split"](v, force)
    motor, brake = ctrl.split(v, force)
    np.testing.assert_allclose(np.array(motor_ca).ravel(), motor, atol=1e-9)
    np.testing.assert_allclose(np.array(brake_ca).ravel(), brake, atol=1e-9)


def test_mean_speed_step_is_the_same_in_casadi(models):
    veh = models.vehicle
    v_sym, f_sym = ca.SX.sym("v"), ca.SX.sym("F")
    step = ca.Function(
        "step", [v_sym, f_sym], [ex.mean_speed_step(v_sym, f_sym, veh, 1.0, ex.CASADI)]
    )
    v = np.linspace(0.0, 40.0, 9)
    force = np.linspace(-8000.0, 6000.0, 9)
    np.testing.assert_allclose(
        np.array(step(v, force)).ravel(),
        ex.mean_speed_step(v, force, veh, 1.0, ex.NUMPY),
        rtol=1e-12,
    )


def brute_force_split(ctrl, v: float, net_force: float, f_b_max: float, n: int = 20001):
    """Cheapest P_mot over a fine F_m grid with F_b = F_m - F, F_b in [0, F_b,max], F_m F_b <= 0."""
    grid = np.linspace(float(ctrl.force_min_N(v)), float(ctrl.force_max_N(v)), n)
    fm = np.union1d(grid, [max(net_force, 0.0)])  # F >= 0 is met only by F_b = 0, F_m = F
    fb = fm - net_force
    ok = (fb >= -1e-9) & (fb <= f_b_max) & (fm * fb <= 1e-9)
    cost = ctrl.motor_power_W(v, fm[ok])
    k = int(np.argmin(cost))
    return fm[ok][k], fb[ok][k], cost[k]


@pytest.mark.parametrize("v", [0.5, 5.0, 12.0, 25.0, 39.0])
@pytest.mark.parametrize("net_force", [-9000.0, -4000.0, -1500.0, -300.0, 0.0, 800.0, 1800.0])
def test_closed_form_split_equals_brute_force(models, v, net_force):
    ctrl = models.controller
    if net_force > ctrl.force_max_N(v):
        pytest.skip("net force beyond the motor's limit at this speed")
    fm, fb = (float(x) for x in ctrl.split(v, net_force))
    assert fm - fb == pytest.approx(net_force, abs=1e-9)
    assert fm * fb <= 0.0 and fb >= 0.0
    _, _, best = brute_force_split(ctrl, v, net_force, models.vehicle.brake_force_max_N)
    cost = float(ctrl.motor_power_W(v, fm))
    grid_step = 2 * float(ctrl.force_max_N(v)) / 20000
    assert cost <= best + 1e-9
    assert cost >= best - abs(v) * 2 * grid_step  # within one grid step's worth of power


def test_split_equals_the_papers_quantised_input_grid(models):
    """On a small (F_m, F_b) grid, the cheapest pair per net force costs what the split does."""
    ctrl = models.controller
    v = 18.0
    fm_grid = np.linspace(-3000.0, 2000.0, 11)  # 500 N steps
    fb_grid = np.linspace(0.0, 5000.0, 11)
    pairs = [(fm, fb) for fm in fm_grid for fb in fb_grid if fm * fb <= 0.0]
    for net in sorted({round(fm - fb, 6) for fm, fb in pairs}):
        best = min(
            float(ctrl.motor_power_W(v, fm)) for fm, fb in pairs if abs(fm - fb - net) < 1e-6
        )
        fm_split, _ = ctrl.split(v, net)
        on_grid = fm_grid[np.argmin(np.abs(fm_grid - fm_split))]  # the grid's nearest F_m
        assert float(ctrl.motor_power_W(v, fm_split)) <= best + 1e-9
        assert float(ctrl.motor_power_W(v, on_grid)) == pytest.approx(best, abs=v * 500.0)


def test_mean_speed_step_conserves_energy(models):
    veh = models.vehicle
    rng = np.random.default_rng(2)
    v = rng.uniform(0.0, 40.0, 1000)
    force = rng.uniform(-3000.0, 6000.0, 1000)
    v_next = ex.mean_speed_step(v, force, veh, 1.0, ex.NUMPY)
    keep = v_next >= 0.0
    v, force, v_next = v[keep], force[keep], v_next[keep]
    dx = 0.5 * (v + v_next)
    kinetic = 0.5 * veh.mass_kg * (v_next**2 - v**2)
    np.testing.assert_allclose(
        force * dx, kinetic + ex.road_load_N(dx, veh) * dx, rtol=1e-9, atol=1e-6
    )


def test_battery_energy_balance_over_a_drive(models):
    """Battery energy = change of kinetic energy + road and brake dissipation + motor losses."""
    rng = np.random.default_rng(3)
    veh = models.vehicle
    v = 0.0
    kinetic0 = 0.0
    battery = dissipation = losses = 0.0
    for k in range(600):
        fm = rng.uniform(-6000.0, 6000.0) if k % 50 < 40 else rng.uniform(-6000, 0)
        fb = rng.uniform(0.0, 4000.0) if fm <= 0.0 else 0.0
        step = step_vehicle(models, v, fm, fb, 1.0, 40.0)
        v_mean = step.distance_m / step.moving_time_s if step.moving_time_s > 0 else 0.0
        battery += step.plant_energy_J
        dissipation += (step.road_load_N + step.brake_force_N) * step.distance_m
        losses += step.plant_energy_J - step.motor_force_N * v_mean * step.moving_time_s
        v = step.speed_next_mps
    kinetic = 0.5 * veh.mass_kg * v**2 - kinetic0
    assert battery == pytest.approx(kinetic + dissipation + losses, rel=1e-3)
    assert battery > 0.0 and losses > 0.0
