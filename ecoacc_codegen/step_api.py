"""Constants of the exported step API that Python, the generated C and the HiL share.

The C headers are rendered from here (``ecoacc_types.h``, the ECU's generated header),
the Python reference of the step functions and the HiL plant read the same names.
:data:`STEP_SIGNALS` declares the step's inputs and outputs once: the C structs, the
ctypes binding, the FMU variables, the reference records and the CAN mapping follow it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag
from typing import Literal

#: the HiL messages (hil/ecoacc.dbc): the plant's state, the ECU's command and its plan
STATE_MESSAGE = "EcoAccState"
COMMAND_MESSAGE = "EcoAccCommand"
PLAN_MESSAGE = "EcoAccCommandPlan"


@dataclass(frozen=True)
class StepSignal:
    """One field of ``ecoacc_input_t`` / ``ecoacc_output_t`` and its CAN signal.

    ``c_type`` double is a physical value (scaled, rounded and clamped on CAN); an integer
    type is a flag or bit word, copied raw (masked to the signal's width).
    """

    name: str  # the C field, the Python attribute and the FMU variable
    direction: Literal["input", "output"]
    c_type: Literal["double", "uint8_t", "uint32_t"]
    unit: str | None  # the FMU unit (None: a flag or a bit word)
    doc: str  # the comment of the C field
    can_message: str
    can_signal: str

    @property
    def is_real(self) -> bool:
        return self.c_type == "double"

    @property
    def c_declaration(self) -> str:
        return f"{self.c_type} {self.name};"


#: the step's signals, in the order of the C structs (and the FMU's value references)
STEP_SIGNALS = (
    StepSignal(
        "gap_m", "input", "double", "m", "distance to the front vehicle, m (> 0)",
        STATE_MESSAGE, "Gap",
    ),
    StepSignal(
        "speed_mps", "input", "double", "m/s", "host speed, m/s (>= 0)",
        STATE_MESSAGE, "HostSpeed",
    ),
    StepSignal(
        "front_speed_mps", "input", "double", "m/s", "front vehicle speed, m/s (>= 0)",
        STATE_MESSAGE, "FrontSpeed",
    ),
    StepSignal(
        "valid", "input", "uint8_t", None, "1: a target is measured (0: none, speed held)",
        STATE_MESSAGE, "Valid",
    ),
    StepSignal(
        "motor_force_N", "output", "double", "N",
        "wheel force of the motor, N (< 0: regeneration)", COMMAND_MESSAGE, "MotorForce",
    ),
    StepSignal(
        "brake_force_N", "output", "double", "N", "friction brake force, N (>= 0)",
        COMMAND_MESSAGE, "BrakeForce",
    ),
    StepSignal(
        "status", "output", "uint32_t", None, "ECOACC_STATUS_* bits",
        COMMAND_MESSAGE, "Status",
    ),
)  # fmt: skip


def step_inputs() -> tuple[StepSignal, ...]:
    """The fields of ``ecoacc_input_t``, in order."""
    return tuple(s for s in STEP_SIGNALS if s.direction == "input")


def step_outputs() -> tuple[StepSignal, ...]:
    """The fields of ``ecoacc_output_t``, in order."""
    return tuple(s for s in STEP_SIGNALS if s.direction == "output")


class Status(IntFlag):
    """Status bits of a step's output (OR-ed; 0 is a normal step)."""

    OK = 0x00
    INPUT_INVALID = 0x01
    INPUT_CLAMPED = 0x02
    NO_FEASIBLE = 0x04
    OUTPUT_LIMITED = 0x08
    MODEL_ERROR = 0x10
    #: set by the ECU program, not a step function: the command is its fallback
    FALLBACK = 0x80


#: What each step-function status bit means (the comment in ``ecoacc_types.h``).
STEP_STATUS_DOCS = {
    Status.OK: "",
    Status.INPUT_INVALID: "invalid flag or non-finite target: speed held; non-finite "
    "speed: fallback",
    Status.INPUT_CLAMPED: "an input outside its range was clamped",
    Status.NO_FEASIBLE: "no candidate keeps every limit: hardest brake when too close, "
    "hold or regain speed when too far",
    Status.OUTPUT_LIMITED: "the raw command was limited to the actuators",
    Status.MODEL_ERROR: "a network returned a non-finite value",
}

#: Fallback deceleration when the inputs cannot be trusted (a gentle, always-safe stop).
FALLBACK_DECEL_MPS2 = 2.0

#: Commands of the next control periods the ECU sends after each command (the plan frame
#: holds this many); ``[hil] plan_steps`` is this or 0.
PLAN_STEPS = 2
