"""Property tests of the exported step functions over the whole input space (hypothesis).

The C in generated/ is loaded with ctypes and driven with arbitrary inputs (NaN,
infinities, huge and negative values, any validity byte), arbitrary state bytes,
and sequences of inputs with the state carried across steps. Whatever arrives:
the command is finite, F_b in [0, F_b,max], F_m within the Python model's
[F_m,min(v), F_m,max(v)] at the sanitised host speed, F_m F_b <= 0, and the status
flags every rejected or clamped input.
"""

from __future__ import annotations

import math

import pytest
from c_harness import GENERATED, have
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecoacc_codegen.config import Config
from ecoacc_codegen.model import build_models
from ecoacc_codegen.step_api import Status
from ecoacc_codegen.verify.cbinding import ExportedC

CONFIG = Config()
MODELS = build_models(CONFIG)
LIMIT_TOLERANCE_N = 1e-6  # the same limit computed in C and in numpy
#: examples per policy; ADP's step is about 25 million instructions, so fewer
EXAMPLES = {"adp": 40, "dp2": 80}
DEFAULT_EXAMPLES = 150

any_float = st.floats(allow_nan=True, allow_infinity=True)
gap = st.one_of(st.floats(-10.0, 2100.0), any_float)
speed = st.one_of(st.floats(-2.0, 45.0), any_float)
valid = st.one_of(st.just(1), st.integers(0, 255))
step_input = st.tuples(gap, speed, speed, valid)


@pytest.fixture(scope="module")
def exported():
    if not have("gcc"):
        pytest.skip("gcc not installed: run scripts/setup.sh")
    return ExportedC(GENERATED)


def _policies() -> list[str]:
    import json

    manifest = json.loads((GENERATED / "manifest.json").read_text())
    return sorted(
        n for n, c in manifest["components"].items() if c["role"].startswith("controller")
    )


def _limit_speed(speed_mps: float) -> float:
    v = speed_mps if math.isfinite(speed_mps) else 0.0
    return min(max(v, 0.0), CONFIG.constraints.speed_max_mps)


def check_command(x: tuple[float, float, float, int], out: tuple[float, float, int]) -> None:
    gap_m, speed_mps, front_mps, valid_flag = x
    motor, brake, status = out
    assert math.isfinite(motor) and math.isfinite(brake), (x, out)
    assert 0.0 <= brake <= MODELS.vehicle.brake_force_max_N, (x, out)
    v = _limit_speed(speed_mps)
    low = float(MODELS.controller.force_min_N(v))
    high = float(MODELS.controller.force_max_N(v))
    assert low - LIMIT_TOLERANCE_N <= motor <= high + LIMIT_TOLERANCE_N, (x, out, low, high)
    assert motor * brake <= 0.0, (x, out)
    values = (gap_m, speed_mps, front_mps)
    rejected = valid_flag != 1 or not all(math.isfinite(u) for u in values)
    assert bool(status & Status.INPUT_INVALID) == rejected, (x, out)
    if not rejected:
        c = CONFIG.constraints
        clamped = not (
            0.0 <= gap_m <= c.gap_max_m
            and 0.0 <= speed_mps <= c.speed_max_mps
            and 0.0 <= front_mps <= c.speed_max_mps
        )
        assert bool(status & Status.INPUT_CLAMPED) == clamped, (x, out)


def _settings(policy: str):
    return settings(
        max_examples=EXAMPLES.get(policy, DEFAULT_EXAMPLES),
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
        derandomize=True,
    )


@pytest.mark.slow
@pytest.mark.parametrize("policy", _policies())
def test_any_sequence_of_inputs_gives_a_safe_command(exported, policy):
    step = exported.step_function(policy)

    @_settings(policy)
    @given(st.lists(step_input, min_size=1, max_size=12))
    def run(inputs):
        step.reset()
        for x in inputs:
            check_command(x, step.step(*x))

    run()


@pytest.mark.slow
@pytest.mark.parametrize("policy", _policies())
def test_any_state_bytes_give_a_safe_command(exported, policy):
    """A corrupted state struct (e.g. a memory fault) still gives safe commands."""
    step = exported.step_function(policy)

    @_settings(policy)
    @given(st.binary(min_size=32, max_size=32), st.lists(step_input, min_size=1, max_size=4))
    def run(state, inputs):
        step.set_state_bytes(state)
        for x in inputs:
            check_command(x, step.step(*x))

    run()


def test_the_property_check_catches_an_unsafe_command():
    """check_command is live: a throttle with the brake on, or a NaN, fails it."""
    x = (50.0, 10.0, 10.0, 1)
    with pytest.raises(AssertionError):
        check_command(x, (100.0, 50.0, 0))
    with pytest.raises(AssertionError):
        check_command(x, (math.nan, 0.0, 0))
    with pytest.raises(AssertionError):
        check_command((math.nan, 10.0, 10.0, 1), (0.0, 0.0, 0))  # rejected but not flagged


def test_model_functions_in_c_equal_the_python_model(exported):
    """ecoacc_model.c is generated from expressions.py: same values as numpy, to the last bits."""
    import ctypes

    import numpy as np

    from ecoacc_codegen.model import expressions as ex

    lib = exported.lib
    for name in ("ecoacc_motor_power_W", "ecoacc_mean_speed_step_mps", "ecoacc_road_load_N"):
        getattr(lib, name).restype = ctypes.c_double
    lib.ecoacc_motor_power_W.argtypes = [ctypes.c_double, ctypes.c_double]
    lib.ecoacc_mean_speed_step_mps.argtypes = [ctypes.c_double, ctypes.c_double]
    lib.ecoacc_road_load_N.argtypes = [ctypes.c_double]
    rng = np.random.default_rng(3)
    veh, dt = MODELS.vehicle, CONFIG.simulation.time_step_s
    for v, f in zip(rng.uniform(0, 40, 300), rng.uniform(-8000, 6000, 300), strict=True):
        cases = [
            (lib.ecoacc_motor_power_W(v, f), MODELS.controller.motor_power_W(v, f)),
            (lib.ecoacc_mean_speed_step_mps(v, f), ex.mean_speed_step(v, f, veh, dt, ex.NUMPY)),
            (lib.ecoacc_road_load_N(v), ex.road_load_N(v, veh)),
            (lib.ecoacc_motor_force_max_N(v), MODELS.controller.force_max_N(v)),
        ]
        for c_value, py_value in cases:
            assert c_value == pytest.approx(float(py_value), rel=1e-14, abs=1e-9)
