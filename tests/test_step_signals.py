"""step_api.STEP_SIGNALS declares the step's signals once: every binding follows it.

The C header's structs, the ctypes binding, the FMU variables, the DBC's state and command
signals, the reference records and the ECU's C all agree with the table; a signal added
to the table (the front car's acceleration) shows up in each derived binding.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from ecoacc_codegen import step_api
from ecoacc_codegen.can import layout as can_layout
from ecoacc_codegen.can.layout import CanLayout, CommandValues, StateValues
from ecoacc_codegen.export import fmu
from ecoacc_codegen.export.components import (
    ecu_signal_context,
    hil_component,
    step_struct_context,
)
from ecoacc_codegen.export.render import environment
from ecoacc_codegen.resources import dbc_path
from ecoacc_codegen.simulation.policy import Observation
from ecoacc_codegen.step_api import STEP_SIGNALS, StepSignal, step_inputs, step_outputs
from ecoacc_codegen.verify import cbinding
from ecoacc_codegen.verify.reference import StepInput, StepOutput, as_inputs, output_values

GENERATED = Path(__file__).resolve().parents[1] / "generated"
#: the DBC's protection and bookkeeping signals, beside the step's
E2E_SIGNALS = {"Crc", "AliveCounter", "StateCounter"}
FRONT_ACCEL = StepSignal(
    "front_accel_mps2", "input", "double", "m/s2", "front vehicle acceleration, m/s^2",
    step_api.STATE_MESSAGE, "FrontAccel",
)  # fmt: skip


def _struct_fields(header: str, struct: str) -> list[tuple[str, str, str]]:
    body = re.search(r"typedef struct \{\n([^}]*)\n\} " + struct + ";", header)
    assert body, struct
    line = re.compile(r"^\s+(\w+) (\w+);\s+/\* (.*) \*/$")
    return [line.match(row).groups() for row in body.group(1).splitlines()]


def _render_types_header() -> str:
    template = environment().get_template("ecoacc_types.h.j2")
    return template.render(banner="", status_bits=[], comfort=None, **step_struct_context())


def _table(signals) -> list[tuple[str, str, str]]:
    return [(s.c_type, s.name, s.doc) for s in signals]


def test_every_binding_follows_the_table():
    header = (GENERATED / "ecoacc_types.h").read_text()
    assert _struct_fields(header, "ecoacc_input_t") == _table(step_inputs())
    assert _struct_fields(header, "ecoacc_output_t") == _table(step_outputs())
    # the template renders the shipped structs byte for byte (the comments' column included)
    structs = re.compile(r"typedef struct \{.*?\} ecoacc_output_t;\n", re.DOTALL)
    assert structs.search(_render_types_header()).group(0) == structs.search(header).group(0)

    for struct, signals in ((cbinding.CInput, step_inputs()), (cbinding.COutput, step_outputs())):
        assert struct._fields_ == [(s.name, cbinding.CTYPES[s.c_type]) for s in signals]

    variables = fmu.VARIABLES
    assert [(v.name, v.causality, v.unit) for v in variables] == [
        (s.name, s.direction, s.unit) for s in STEP_SIGNALS
    ]
    assert [v.vr for v in variables] == list(range(1, len(STEP_SIGNALS) + 1))
    assert {v.unit for v in variables if v.unit} <= {name for name, _ in fmu.UNITS}

    def names(record, skip=()) -> list[str]:
        return [f.name for f in dataclasses.fields(record) if f.name not in skip]

    assert names(StepInput) == [s.name for s in step_inputs()]
    assert names(StepOutput) == [s.name for s in step_outputs()]
    assert names(StateValues, {"counter"}) == [s.name for s in step_inputs()]
    assert names(CommandValues, {"counter", "state_counter"}) == [s.name for s in step_outputs()]
    assert names(Observation, {"time_s"}) == [s.name for s in step_inputs() if s.is_real]


def test_the_dbc_carries_the_table_signals():
    layout = CanLayout()
    for message in (layout.state, layout.command):
        carried = {s.name for s in message.signals} - E2E_SIGNALS
        assert carried == {s.can_signal for s in layout.signals(message)}, message.name
        for signal in layout.signals(message):
            dbc_signal = message.get_signal_by_name(signal.can_signal)
            if signal.is_real:
                assert dbc_signal.unit == signal.unit
            else:  # copied raw: no scaling
                assert (dbc_signal.scale, dbc_signal.offset) == (1, 0)
    assert {s.can_message for s in step_inputs()} == {step_api.STATE_MESSAGE}
    assert {s.can_message for s in step_outputs()} == {step_api.COMMAND_MESSAGE}


def test_the_ecu_c_and_the_reference_records_follow_the_table():
    config = (GENERATED / "ecu" / "ecu_config.h").read_text()
    policies = re.findall(r"X\((\w+)\)", re.search(r"#define ECU_POLICIES\(X\) (.*)", config)[1])
    hil = hil_component(environment(), dbc_path(), policies)
    for name in ("ecu/ecu_rx.c", "ecu/ecu_config.h"):
        assert hil.files[name].text == (GENERATED / name).read_text(), name
    x = as_inputs([[12.5, 10.0, 11.0, 1]])[0]
    assert x == StepInput(12.5, 10.0, 11.0, 1) and isinstance(x.valid, int)
    assert output_values(StepOutput(-5.0, 2.0, 8)) == [-5.0, 2.0, 8]


@pytest.fixture
def with_front_accel(monkeypatch):
    """STEP_SIGNALS with the front car's acceleration after the front speed."""
    signals = list(STEP_SIGNALS)
    signals.insert(3, FRONT_ACCEL)
    monkeypatch.setattr(step_api, "STEP_SIGNALS", tuple(signals))


def test_an_added_input_reaches_the_header_ctypes_and_fmu(with_front_accel):
    header = _render_types_header()
    fields = _struct_fields(header, "ecoacc_input_t")
    assert fields[3] == ("double", "front_accel_mps2", "front vehicle acceleration, m/s^2")
    # the comments move one column right for the longer declaration
    assert "    double front_accel_mps2;  /* front" in header
    assert "    double gap_m;             /* distance" in header

    struct = cbinding.step_structure("CInput", step_inputs())
    assert [name for name, _ in struct._fields_] == [s.name for s in step_inputs()]
    assert struct(1.0, 2.0, 3.0, -0.5, 1).front_accel_mps2 == -0.5

    variables = {v.name: v for v in fmu.step_variables()}
    accel = variables["front_accel_mps2"]
    assert (accel.vr, accel.macro, accel.kind, accel.causality) == (
        4,
        "FRONT_ACCEL",
        "real",
        "input",
    )
    assert accel.description == "front vehicle acceleration"
    assert variables["valid"].vr == 5 and variables["status"].vr == 8


def test_an_added_input_reaches_the_can_mapping(with_front_accel, tmp_path, monkeypatch):
    # room for it in the state frame: the front speed in 8 bits, the acceleration after it
    dbc = (
        dbc_path()
        .read_text()
        .replace(
            ' SG_ FrontSpeed : 47|16@1+ (0.001,0) [0|65.535] "m/s" Ecu',
            ' SG_ FrontSpeed : 47|8@1+ (0.25,0) [0|63.75] "m/s" Ecu\n'
            ' SG_ FrontAccel : 55|8@1- (0.05,0) [-6.4|6.35] "m/s2" Ecu',
        )
    )
    assert "FrontAccel" in dbc
    (tmp_path / "ecoacc.dbc").write_text(dbc)
    fields = [f.name for f in dataclasses.fields(StateValues)]
    extended = dataclasses.make_dataclass(
        "StateValues", [(n, float) for n in fields[:3]] + [("front_accel_mps2", float)]
        + [("valid", int), ("counter", int, dataclasses.field(default=0))], frozen=True,
    )  # fmt: skip
    monkeypatch.setattr(can_layout, "StateValues", extended)
    layout = CanLayout(tmp_path / "ecoacc.dbc")

    sent = extended(100.0, 20.0, 21.0, -1.23, 1, 5)
    got = layout.decode_state(layout.encode_state(sent))
    assert got.front_accel_mps2 == pytest.approx(-1.25) and got.front_speed_mps == 21.0
    assert (got.gap_m, got.valid, got.counter) == (100.0, 1, 5)

    context, _ = ecu_signal_context(layout, tmp_path / "ecoacc.dbc")
    assert "front_accel_mps2" in context["bridged_fields"]
    rx = environment().get_template("ecu_rx.c.j2").render(banner="", plan_steps=2, **context)
    decode = "in->front_accel_mps2 = ecoacc_can_eco_acc_state_front_accel_decode(msg.front_accel);"
    assert decode in rx
    assert (  # a line over 100 columns is wrapped as clang-format does
        "    bridged->front_accel_mps2 =\n        before->front_accel_mps2 + w * "
        "(now->front_accel_mps2 - before->front_accel_mps2);\n" in rx
    )
