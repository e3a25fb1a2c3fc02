"""HiL frames without a bus: E2E (Python and the exported C), DBC layout, quantisation, faults."""

from __future__ import annotations

import ctypes
import math

import pytest
from c_harness import GENERATED, have

from ecoacc_codegen.can.e2e import (
    CRC8_TEST_VECTORS,
    E2EReceiver,
    Verdict,
    crc8_sae_j1850,
    frame_crc,
    protect,
)
from ecoacc_codegen.can.layout import (
    CanLayout,
    CommandValues,
    PlanValues,
    StateValues,
    c_round,
)
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.hil.link import FaultPlan

LAYOUT = CanLayout()


@pytest.mark.parametrize(("data", "crc"), CRC8_TEST_VECTORS)
def test_crc8_matches_the_autosar_check_values(data, crc):
    assert crc8_sae_j1850(data) == crc


@pytest.fixture(scope="module")
def c_e2e():
    if not have("gcc"):
        pytest.skip("gcc not installed: run scripts/setup.sh")
    from ecoacc_codegen.export.cbinding import ExportedC

    lib = ExportedC(GENERATED).lib
    lib.ecoacc_crc8_sae_j1850.restype = ctypes.c_uint8
    lib.ecoacc_crc8_sae_j1850.argtypes = [ctypes.c_char_p, ctypes.c_uint32]
    lib.ecoacc_e2e_protect.argtypes = [ctypes.c_uint16, ctypes.c_uint8, ctypes.c_char_p]
    lib.ecoacc_e2e_check.restype = ctypes.c_int
    return lib


@pytest.mark.parametrize(("data", "crc"), CRC8_TEST_VECTORS)
def test_c_crc8_matches_the_same_check_values(c_e2e, data, crc):
    assert c_e2e.ecoacc_crc8_sae_j1850(data, len(data)) == crc


def test_c_and_python_protect_frames_identically(c_e2e):
    for data_id in (0x120, 0x121, 0x7FF):
        for counter in range(20):
            payload = bytes((17 * counter + i) & 0xFF for i in range(8))
            buf = ctypes.create_string_buffer(payload, 8)
            c_e2e.ecoacc_e2e_protect(data_id, counter, buf)
            assert buf.raw == protect(data_id, payload, counter)


def test_c_receiver_gives_the_python_verdicts(c_e2e):
    class Rx(ctypes.Structure):
        _fields_ = [("data_id", ctypes.c_uint16), ("last", ctypes.c_uint8), ("has", ctypes.c_uint8)]

    c_rx, py_rx = Rx(), E2EReceiver(0x120)
    c_e2e.ecoacc_e2e_receiver_init(ctypes.byref(c_rx), 0x120)
    codes = {0: Verdict.OK, 1: Verdict.BAD_CRC, 2: Verdict.REPEATED, 3: Verdict.SKIPPED}
    sequence = [0, 1, 2, 2, 4, 5, 6, 15, 0, 1]  # repeat, skip, jump, wrap
    for i, counter in enumerate(sequence):
        frame = bytearray(protect(0x120, bytes(8), counter))
        if i == 6:
            frame[0] ^= 1
        c_verdict = c_e2e.ecoacc_e2e_check(ctypes.byref(c_rx), bytes(frame), 8)
        assert codes[c_verdict] == py_rx.check(bytes(frame)), (i, counter)
    assert py_rx.check(bytes(5)) is Verdict.WRONG_LENGTH


def test_state_and_command_round_trip_within_half_a_raw_step():
    s = StateValues(123.456, 15.2345, 39.9999, 1, 7)
    d = LAYOUT.decode_state(LAYOUT.encode_state(s))
    assert abs(d.gap_m - s.gap_m) <= 0.005 and abs(d.speed_mps - s.speed_mps) <= 0.0005
    assert (d.valid, d.counter) == (1, 7)
    c = CommandValues(-1234.567, 11999.99, 0x0A, 3, 7)
    e = LAYOUT.decode_command(LAYOUT.encode_command(c))
    assert abs(e.motor_force_N - c.motor_force_N) <= 0.01 and e.status == 0x0A
    assert e.state_counter == 7 and e.counter == 3
    assert frame_crc(LAYOUT.state.frame_id, LAYOUT.encode_state(s)) == LAYOUT.encode_state(s)[0]


def test_command_plan_round_trips_within_half_a_raw_step():
    p = PlanValues(((-6150.0, 0.0), (12.4, 11997.6)), counter=9, state_counter=4)
    data = LAYOUT.encode_plan(p)
    assert frame_crc(LAYOUT.plan.frame_id, data) == data[0] and len(data) == 8
    d = LAYOUT.decode_plan(data)
    assert (d.counter, d.state_counter) == (9, 4)
    for (motor, brake), (m, b) in zip(d.commands, p.commands, strict=True):
        assert abs(motor - m) <= 2.5 and abs(brake - b) <= 2.5
    assert d.commands[0][1] == 0.0  # brake over throttle survives the rounding


def test_rounding_is_cs_round_half_away_from_zero():
    assert [c_round(x) for x in (0.5, 1.5, 2.5, -0.5, -2.5, 2.4999999, -1.2)] == [
        1,
        2,
        3,
        -1,
        -3,
        2,
        -1,
    ]


def test_out_of_range_values_are_clamped_to_the_signal():
    d = LAYOUT.quantise_state(StateValues(5000.0, -3.0, math.inf, 1))
    assert d.gap_m == pytest.approx(2621.43) and d.speed_mps == 0.0 and d.front_speed_mps == 0.0


def test_fault_plan_parses_and_refuses_bad_specs():
    plan = FaultPlan.parse("drop=0.05,crc=0.01,delay=50:700,kill=300,seed=3")
    assert (plan.drop, plan.crc, plan.delay_every, plan.delay_ms, plan.kill_at_step) == (
        0.05,
        0.01,
        50,
        700,
        300,
    )
    for bad in ("drop=2", "nonsense=1", "delay=x"):
        with pytest.raises(EcoAccError):
            FaultPlan.parse(bad)


def test_a_bad_dbc_is_refused_with_one_line(tmp_path):
    (tmp_path / "x.dbc").write_text("not a dbc")
    with pytest.raises(EcoAccError, match=r"x\.dbc: not a valid DBC"):
        CanLayout(tmp_path / "x.dbc")
    with pytest.raises(EcoAccError, match="not found"):
        CanLayout(tmp_path / "missing.dbc")


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["dp1", "dp2"])
def test_dbc_resolution_does_not_change_the_decisions_measurably(policy):
    """The same C step with and without the CAN quantisation, closed loop on US06."""
    if not have("gcc"):
        pytest.skip("gcc not installed: run scripts/setup.sh")
    from ecoacc_codegen.config import Config
    from ecoacc_codegen.cycles import load_cycle
    from ecoacc_codegen.export.cbinding import ExportedC
    from ecoacc_codegen.hil.link import SilPolicy
    from ecoacc_codegen.model import build_models
    from ecoacc_codegen.simulation.policy import MotorBrake
    from ecoacc_codegen.simulation.simulator import simulate

    class Unquantised:
        name = policy

        def __init__(self, step):
            self.step_function = step

        def reset(self):
            self.step_function.reset()

        def act(self, obs):
            fm, fb, _ = self.step_function.step(obs.gap_m, obs.speed_mps, obs.front_speed_mps)
            return MotorBrake(fm, fb)

    config, exported = Config(), ExportedC(GENERATED)
    models, cycle = build_models(config), load_cycle("us06")
    exact = simulate(Unquantised(exported.step_function(policy)), cycle, models, config)
    bus = simulate(SilPolicy(policy, exported.step_function(policy), LAYOUT), cycle, models, config)
    change = bus.metrics["km_per_kWh"] / exact.metrics["km_per_kWh"] - 1.0
    print(f"{policy}: DBC quantisation changes km/kWh by {100 * change:+.4f} %")
    assert abs(change) < 1e-3


def test_hil_without_socketcan_and_without_uml_says_how_to_get_vcan(capsys):
    from ecoacc_codegen.cli.main import main
    from ecoacc_codegen.hil.uml import kernel_has_can

    if kernel_has_can():
        pytest.skip("this kernel has SocketCAN")
    code = main(["hil", "--policy", "dp1", "--cycle", "us06", "--uml", "never"])
    err = capsys.readouterr().err
    assert code == 2 and "modprobe vcan" in err and "user-mode-linux" in err


def test_hil_refuses_bad_arguments_with_one_line(capsys, tmp_path):
    from ecoacc_codegen.cli.main import main

    assert main(["hil", "--policy", "dp1", "--cycle", "us06", "--generated", str(tmp_path)]) == 2
    assert "no export here" in capsys.readouterr().err
    assert main(["hil", "--policy", "dp1", "--cycle", "us06", "--inject", "melt=1"]) == 2
    assert "unknown fault 'melt'" in capsys.readouterr().err
