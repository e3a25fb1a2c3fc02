"""HiL frames without a bus: E2E Profile 1 (Python, the exported C and the autosar-e2e
package on the same frames), the ECU's and the plant's receive paths on any input, DBC
layout, quantisation, faults."""

from __future__ import annotations

import ctypes
import math
import random

import e2e as autosar_e2e
import pytest
from c_harness import GENERATED, have
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecoacc_codegen.can.e2e import (
    CRC8_TEST_VECTORS,
    E2E_E_INPUTERR_WRONG,
    E2E_E_OK,
    P01_COUNTER_MODULO,
    DataIdMode,
    E2EReceiver,
    P01Config,
    P01Receiver,
    P01Status,
    Verdict,
    crc8_sae_j1850,
    protect,
)
from ecoacc_codegen.can.layout import (
    COMMAND_MESSAGE,
    PLAN_MESSAGE,
    STATE_MESSAGE,
    CanLayout,
    CommandValues,
    PlanValues,
    StateValues,
    c_round,
)
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.hil.link import FaultPlan

LAYOUT = CanLayout()
STATE_E2E = LAYOUT.e2e[STATE_MESSAGE]
LIBRARY_MODES = {
    DataIdMode.BOTH: autosar_e2e.p01.E2E_P01_DATAID_BOTH,
    DataIdMode.ALT: autosar_e2e.p01.E2E_P01_DATAID_ALT,
    DataIdMode.LOW: autosar_e2e.p01.E2E_P01_DATAID_LOW,
    DataIdMode.NIBBLE: autosar_e2e.p01.E2E_P01_DATAID_NIBBLE,
}


def library_check(config: P01Config, frame: bytes) -> bool:
    return autosar_e2e.p01.e2e_p01_check(
        bytearray(frame), config.data_id, data_id_mode=LIBRARY_MODES[config.data_id_mode]
    )


def library_protect(config: P01Config, payload: bytes, counter: int) -> bytes:
    """The library's E2E_P01Protect, with the frame's counter set to ``counter``."""
    frame = bytearray(payload)
    frame[1] = (frame[1] & 0xF0) | counter
    autosar_e2e.p01.e2e_p01_protect(
        frame,
        config.data_id,
        data_id_mode=LIBRARY_MODES[config.data_id_mode],
        increment_counter=False,
    )
    return bytes(frame)


# -- the CRC ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("data", "crc"), CRC8_TEST_VECTORS)
def test_crc8_matches_the_autosar_check_values_and_the_library(data, crc):
    assert crc8_sae_j1850(data) == crc == autosar_e2e.crc.calculate_crc8(data)


def test_the_dbc_declares_profile_1_for_every_message():
    assert set(LAYOUT.e2e) == {STATE_MESSAGE, COMMAND_MESSAGE, PLAN_MESSAGE}
    ids = {c.data_id for c in LAYOUT.e2e.values()}
    assert len(ids) == 3  # each message its own data ID, and none of them its CAN ID
    assert not ids & {LAYOUT.state.frame_id, LAYOUT.command.frame_id, LAYOUT.plan.frame_id}
    for config in LAYOUT.e2e.values():
        assert config.data_id_mode is DataIdMode.BOTH and config.max_delta_counter_init >= 1


@pytest.mark.parametrize("mode", list(DataIdMode))
def test_python_protects_as_the_library_on_every_counter_and_random_payloads(mode):
    config = P01Config(0x1A2B if mode is not DataIdMode.NIBBLE else 0x0123, mode)
    rng = random.Random(int(mode))
    for counter in range(P01_COUNTER_MODULO):
        for _ in range(20):
            payload = bytes(rng.randrange(256) for _ in range(8))
            ours = protect(config, payload, counter)
            assert ours == library_protect(config, payload, counter), (counter, payload.hex())
            assert library_check(config, ours)


def test_the_librarys_own_vectors():
    """autosar-e2e's test frames (data ID 0x123, zero payload, counters 0 and 1)."""
    expected = {
        DataIdMode.BOTH: ("cc00", "9101"),
        DataIdMode.ALT: ("ce00", "0201"),
        DataIdMode.LOW: ("ce00", "9301"),
        DataIdMode.NIBBLE: ("2a10", "7711"),
    }
    for mode, frames in expected.items():
        config = P01Config(0x123, mode)
        for counter, head in enumerate(frames):
            assert protect(config, bytes(8), counter)[:2].hex() == head, mode


def test_protect_refuses_what_profile_1_cannot_send():
    with pytest.raises(EcoAccError, match=r"outside 0\.\.14"):
        protect(STATE_E2E, bytes(8), 15)
    with pytest.raises(EcoAccError, match="8-byte"):
        protect(STATE_E2E, bytes(5), 0)


# -- the receiver's state machine ------------------------------------------------------------
def _frames(config, counters, payload=bytes(8)):
    return [protect(config, payload, c % P01_COUNTER_MODULO) for c in counters]


def test_the_state_machine_on_loss_within_and_beyond_the_delta():
    """MaxDeltaCounterInit 1 as in the spec's example: after counter 1 the next frame may
    carry 2 or 3, not 4; each check without new data allows one more."""
    config = P01Config(0x0E20, max_delta_counter_init=1, sync_counter_init=1)
    rx = P01Receiver(config)
    S = P01Status
    steps = [
        (0, S.INITIAL),
        (1, S.OK),
        (3, S.OKSOMELOST),  # one lost
        (3, S.REPEATED),
        (4, S.OK),
        (7, S.WRONGSEQUENCE),  # two lost: beyond the delta; resynchronises on 7
        (8, S.SYNC),  # SyncCounterInit frames of the resynchronisation
        (9, S.OK),
        (None, S.NONEWDATA),
        (12, S.OKSOMELOST),  # two lost, but one check without new data between
        (13, S.OK),
        (14, S.OK),
        (0, S.OK),  # the counter wraps at 15
    ]
    for counter, status in steps:
        frame = None if counter is None else protect(config, bytes(8), counter)
        assert rx.check(frame) == E2E_E_OK
        assert rx.status is status, (counter, rx.status, status)
    assert rx.lost_data == 0
    bad = bytearray(protect(config, bytes(8), 1))
    bad[5] ^= 0x10
    rx.check(bytes(bad))
    assert rx.status is S.WRONGCRC
    invalid = bytearray(bytes(8))
    invalid[1] = 0x0F
    assert rx.check(bytes(invalid)) == E2E_E_INPUTERR_WRONG and rx.status is S.WRONGCRC


def test_too_many_repeats_make_the_receiver_resynchronise():
    """More than MaxNoNewOrRepeatedData repeats in a row: the next frames are SYNC (the
    trigger and SyncCounterInit more), then OK again."""
    config = P01Config(0x0E20, max_delta_counter_init=1, max_no_new_or_repeated_data=1)
    rx = P01Receiver(config)
    statuses = []
    for frame in _frames(config, [0, 1, 1, 1, 2, 3, 4]):
        rx.check(frame)
        statuses.append(rx.status)
    S = P01Status
    assert statuses == [S.INITIAL, S.OK, S.REPEATED, S.REPEATED, S.SYNC, S.SYNC, S.OK]
    usable = E2EReceiver(config)
    verdicts = [usable.check(f) for f in _frames(config, [0, 1, 1, 1, 2, 3, 4])]
    assert [v.usable for v in verdicts] == [True, True, False, False, False, False, True]


# -- the C: the same functions on the same frames ---------------------------------------------
class CConfig(ctypes.Structure):
    _fields_ = [
        ("data_id", ctypes.c_uint16),
        ("data_id_mode", ctypes.c_uint8),
        ("max_delta_counter_init", ctypes.c_uint8),
        ("max_no_new_or_repeated_data", ctypes.c_uint8),
        ("sync_counter_init", ctypes.c_uint8),
    ]

    @classmethod
    def of(cls, c: P01Config) -> CConfig:
        return cls(
            c.data_id,
            int(c.data_id_mode),
            c.max_delta_counter_init,
            c.max_no_new_or_repeated_data,
            c.sync_counter_init,
        )


class CCheckState(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_uint8)
        for name in (
            "last_valid_counter",
            "max_delta_counter",
            "wait_for_first_data",
            "lost_data",
            "status",
            "sync_counter",
            "no_new_or_repeated_data_counter",
        )
    ]


class CProtectState(ctypes.Structure):
    _fields_ = [("counter", ctypes.c_uint8)]


@pytest.fixture(scope="module")
def c_e2e():
    if not have("gcc"):
        pytest.skip("gcc not installed: run scripts/setup.sh")
    from ecoacc_codegen.verify.cbinding import ExportedC

    lib = ExportedC(GENERATED).lib
    lib.ecoacc_crc8_sae_j1850.restype = ctypes.c_uint8
    lib.ecoacc_crc8_sae_j1850.argtypes = [ctypes.c_char_p, ctypes.c_uint32]
    lib.ecoacc_e2e_p01_protect.restype = ctypes.c_uint8
    lib.ecoacc_e2e_p01_protect.argtypes = [
        ctypes.POINTER(CConfig),
        ctypes.POINTER(CProtectState),
        ctypes.c_char_p,
    ]
    lib.ecoacc_e2e_p01_check.restype = ctypes.c_uint8
    lib.ecoacc_e2e_p01_check.argtypes = [
        ctypes.POINTER(CConfig),
        ctypes.POINTER(CCheckState),
        ctypes.c_char_p,
    ]
    lib.ecoacc_e2e_p01_usable.restype = ctypes.c_uint8
    return lib


def c_protect(lib, config: P01Config, payload: bytes, counter: int) -> bytes:
    buf = ctypes.create_string_buffer(payload, 8)
    state = CProtectState(counter)
    assert lib.ecoacc_e2e_p01_protect(ctypes.byref(CConfig.of(config)), state, buf) == E2E_E_OK
    assert state.counter == (counter + 1) % P01_COUNTER_MODULO
    return buf.raw


class CReceiver:
    """The exported C's E2E_P01Check with its state, for one message."""

    def __init__(self, lib, config: P01Config) -> None:
        self.lib, self.config = lib, CConfig.of(config)
        self.state = CCheckState()
        lib.ecoacc_e2e_p01_check_init(ctypes.byref(self.state))

    def check(self, frame: bytes | None) -> int:
        data = None if frame is None else ctypes.create_string_buffer(frame, 8)
        return self.lib.ecoacc_e2e_p01_check(
            ctypes.byref(self.config), ctypes.byref(self.state), data
        )

    def fields(self) -> tuple[int, ...]:
        return tuple(getattr(self.state, name) for name, _ in CCheckState._fields_)


def py_fields(rx: P01Receiver) -> tuple[int, ...]:
    return (
        rx.last_valid_counter,
        rx.max_delta_counter,
        int(rx.wait_for_first_data),
        rx.lost_data,
        int(rx.status),
        rx.sync_counter,
        rx.no_new_or_repeated_data_counter,
    )


@pytest.mark.parametrize(("data", "crc"), CRC8_TEST_VECTORS)
def test_c_crc8_matches_the_same_check_values(c_e2e, data, crc):
    assert c_e2e.ecoacc_crc8_sae_j1850(data, len(data)) == crc


def test_the_exported_configs_are_the_dbcs(c_e2e):
    for name, config in LAYOUT.e2e.items():
        symbol = {STATE_MESSAGE: "state", COMMAND_MESSAGE: "command", PLAN_MESSAGE: "command_plan"}
        c = CConfig.in_dll(c_e2e, f"ecoacc_e2e_eco_acc_{symbol[name]}")
        assert (c.data_id, c.data_id_mode, c.max_delta_counter_init) == (
            config.data_id,
            int(config.data_id_mode),
            config.max_delta_counter_init,
        )
        assert (c.max_no_new_or_repeated_data, c.sync_counter_init) == (
            config.max_no_new_or_repeated_data,
            config.sync_counter_init,
        )


@pytest.mark.parametrize("mode", list(DataIdMode))
def test_c_protects_as_python_and_the_library_accepts_it(c_e2e, mode):
    config = P01Config(0x0123 if mode is DataIdMode.NIBBLE else 0xBEEF, mode)
    rng = random.Random(100 + int(mode))
    for counter in range(P01_COUNTER_MODULO):
        for _ in range(20):
            payload = bytes(rng.randrange(256) for _ in range(8))
            frame = c_protect(c_e2e, config, payload, counter)
            assert frame == protect(config, payload, counter)
            assert library_check(config, frame)


@pytest.mark.parametrize("mode", list(DataIdMode))
def test_library_frames_pass_the_c_and_python_receivers(c_e2e, mode):
    """The library's protect, counter by counter (its own increment, 0..14, twice round):
    INITIAL, then OK on every frame, in C and in Python."""
    config = P01Config(0x0123 if mode is DataIdMode.NIBBLE else 0x0E20, mode)
    c_rx, py_rx = CReceiver(c_e2e, config), P01Receiver(config)
    rng = random.Random(7)
    frame = bytearray(8)
    frame[1] = 0x0E  # the library increments before it protects: the first frame has 0
    for k in range(2 * P01_COUNTER_MODULO + 1):
        for i in range(2, 8):
            frame[i] = rng.randrange(256)
        autosar_e2e.p01.e2e_p01_protect(
            frame, config.data_id, data_id_mode=LIBRARY_MODES[mode], increment_counter=True
        )
        assert frame[1] & 0x0F == k % P01_COUNTER_MODULO
        assert c_rx.check(bytes(frame)) == py_rx.check(bytes(frame)) == E2E_E_OK
        expected = P01Status.INITIAL if k == 0 else P01Status.OK
        assert py_rx.status is expected and c_rx.state.status == expected
        assert c_rx.fields() == py_fields(py_rx)


def test_corrupted_frames_are_rejected_by_all_three_alike(c_e2e):
    """Every single-bit error of a protected frame, a counter of 15, another data ID: the
    library's check, the C and the Python receiver reject each (a fresh receiver each)."""
    config = STATE_E2E
    rng = random.Random(3)
    good = [
        protect(config, bytes(rng.randrange(256) for _ in range(8)), c)
        for c in range(P01_COUNTER_MODULO)
    ]
    cases = []
    for frame in good:
        for bit in range(64):
            bad = bytearray(frame)
            bad[bit // 8] ^= 1 << (bit % 8)
            cases.append(bytes(bad))
    for frame in good:
        cases.append(protect(P01Config(config.data_id ^ 0x0100), frame, frame[1] & 0x0F))
    for bad in cases:
        lib_ok = library_check(config, bad)
        py_rx, c_rx = P01Receiver(config), CReceiver(c_e2e, config)
        py_ret, c_ret = py_rx.check(bad), c_rx.check(bad)
        assert py_ret == c_ret and c_rx.fields() == py_fields(py_rx)
        py_ok = py_ret == E2E_E_OK and py_rx.status is P01Status.INITIAL
        # a flipped counter bit that gives 15 is an input error; every other one a bad CRC
        # (CRC-8 detects every single-bit error)
        assert not lib_ok and not py_ok, bad.hex()
        if bad[1] & 0x0F == 15:
            assert py_ret == E2E_E_INPUTERR_WRONG
        else:
            assert py_rx.status is P01Status.WRONGCRC


def _sequence_case(config, ops):
    """Frames from ``ops``: ("frame", counter, corrupt) or ("none",)."""
    frames = []
    for op in ops:
        if op[0] == "none":
            frames.append(None)
            continue
        _, counter, payload, corrupt = op
        frame = bytearray(protect(config, payload, counter))
        if corrupt is not None:
            frame[corrupt // 8] ^= 1 << (corrupt % 8)
        frames.append(bytes(frame))
    return frames


def test_c_and_python_receivers_agree_on_sequences_with_loss(c_e2e):
    """Sender sequences with loss within and beyond the allowed delta, repeats, bad CRCs and
    checks without new data: the C's status and whole state equal Python's at every step,
    and the library rejects exactly the frames that end as WRONGCRC or an input error."""
    rng = random.Random(11)
    for config in (
        STATE_E2E,
        P01Config(0x0E20, max_delta_counter_init=1, max_no_new_or_repeated_data=0),
        P01Config(0x0E20, DataIdMode.ALT, 3, 5, 0),
        P01Config(0x0123, DataIdMode.NIBBLE, 0, 14, 14),
    ):
        for _ in range(30):
            counter, ops = 0, []
            for _ in range(60):
                r = rng.random()
                if r < 0.1:
                    counter += rng.choice([1, 2, 3, 4, 7])  # lost frames
                elif r < 0.15:
                    counter -= 1  # a repeat
                elif r < 0.2:
                    ops.append(("none",))
                payload = bytes(rng.randrange(256) for _ in range(8))
                corrupt = rng.randrange(64) if rng.random() < 0.05 else None
                ops.append(("frame", counter % P01_COUNTER_MODULO, payload, corrupt))
                counter += 1
            py_rx, c_rx = P01Receiver(config), CReceiver(c_e2e, config)
            for frame in _sequence_case(config, ops):
                assert py_rx.check(frame) == c_rx.check(frame)
                assert c_rx.fields() == py_fields(py_rx)
                if frame is not None:
                    rejected = py_rx.status is P01Status.WRONGCRC or frame[1] & 0x0F == 15
                    assert library_check(config, frame) is not rejected


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.one_of(
            st.none(),
            st.binary(min_size=0, max_size=12),
            st.tuples(st.integers(0, 14), st.binary(min_size=8, max_size=8)),
        ),
        max_size=40,
    ),
    st.integers(0, 14),
    st.integers(0, 14),
    st.integers(0, 14),
    st.sampled_from(list(DataIdMode)),
)
def test_any_input_in_any_order_python_and_c_alike(
    c_e2e, inputs, max_delta, max_no_new, sync_init, mode
):
    """Hypothesis: any bytes of any length, protected frames with any counter, checks
    without new data, in any order, on any valid configuration: the Python frame receiver
    never raises, its state stays in range, and the C's state is the same after every step."""
    config = P01Config(
        0x0123 if mode is DataIdMode.NIBBLE else 0x0E20, mode, max_delta, max_no_new, sync_init
    )
    receiver, c_rx = E2EReceiver(config), CReceiver(c_e2e, config)
    for item in inputs:
        if item is None:
            receiver.state.check(None)
            c_rx.check(None)
        else:
            frame = protect(config, item[1], item[0]) if isinstance(item, tuple) else item
            verdict = receiver.check(frame)
            assert isinstance(verdict, Verdict)
            if len(frame) == 8:
                c_rx.check(frame)
            else:
                assert verdict is Verdict.WRONG_LENGTH
        s = receiver.state
        assert 0 <= s.last_valid_counter <= 14 and 0 <= s.max_delta_counter <= 14
        assert 0 <= s.no_new_or_repeated_data_counter <= 14 and 0 <= s.lost_data <= 13
        assert 0 <= s.sync_counter <= sync_init
        assert c_rx.fields() == py_fields(s)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0x120, 0x121, 0x122, 0x7F0, 0x000]),
            st.booleans(),  # remote frame
            st.one_of(
                st.binary(min_size=0, max_size=8),
                st.tuples(st.integers(0, 14), st.binary(min_size=8, max_size=8)),
            ),
        ),
        max_size=30,
    )
)
def test_the_plants_receive_path_on_any_frames(frames):
    """Hypothesis: the plant's receive path (BusPolicy: E2E check, decoding, the command and
    plan bookkeeping) on any frames of any ID and length: no exception, and every command it
    applies is a decoded EcoAccCommand within the DBC's signal ranges."""
    import can

    from ecoacc_codegen.hil.link import BusPolicy
    from ecoacc_codegen.simulation.policy import Observation

    messages = []
    for arbitration_id, remote, body in frames:
        if isinstance(body, tuple):
            config = next(
                (
                    c
                    for n, c in LAYOUT.e2e.items()
                    if LAYOUT.db.get_message_by_name(n).frame_id == arbitration_id
                ),
                STATE_E2E,
            )
            body = protect(config, body[1], body[0])
        messages.append(
            can.Message(
                arbitration_id=arbitration_id,
                data=body,
                is_remote_frame=remote,
                is_extended_id=False,
                timestamp=0.0,
            )
        )

    class ReplayBus:
        def send(self, msg):
            pass

        def recv(self, timeout=None):
            return messages.pop(0) if messages else None

    policy = BusPolicy("fuzz", ReplayBus(), LAYOUT, deadline_s=0.01)
    motor = LAYOUT.command.get_signal_by_name("MotorForce")
    brake = LAYOUT.command.get_signal_by_name("BrakeForce")
    obs = Observation(time_s=0.0, gap_m=30.0, speed_mps=10.0, front_speed_mps=10.0)
    while True:
        action = policy.act(obs)
        assert motor.minimum <= action.motor_force_N <= motor.maximum
        assert brake.minimum <= action.brake_force_N <= brake.maximum
        if not messages:
            break


def test_state_and_command_round_trip_within_half_a_raw_step():
    s = StateValues(123.456, 15.2345, 39.9999, 1, 7)
    d = LAYOUT.decode_state(LAYOUT.encode_state(s))
    assert abs(d.gap_m - s.gap_m) <= 0.005 and abs(d.speed_mps - s.speed_mps) <= 0.0005
    assert (d.valid, d.counter) == (1, 7)
    c = CommandValues(-1234.567, 11999.99, 0x0A, 3, 7)
    e = LAYOUT.decode_command(LAYOUT.encode_command(c))
    assert abs(e.motor_force_N - c.motor_force_N) <= 0.01 and e.status == 0x0A
    assert e.state_counter == 7 and e.counter == 3
    assert library_check(STATE_E2E, LAYOUT.encode_state(s))


def test_command_plan_round_trips_within_half_a_raw_step():
    p = PlanValues(((-6150.0, 0.0), (12.4, 11997.6)), counter=9, state_counter=4)
    data = LAYOUT.encode_plan(p)
    assert library_check(LAYOUT.e2e[PLAN_MESSAGE], data) and len(data) == 8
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
    from ecoacc_codegen.hil.link import SilPolicy
    from ecoacc_codegen.model import build_models
    from ecoacc_codegen.simulation.policy import MotorBrake
    from ecoacc_codegen.simulation.simulator import simulate
    from ecoacc_codegen.verify.cbinding import ExportedC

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
