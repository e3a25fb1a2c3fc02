"""Constants of the exported step API that Python, the generated C and the HiL share.

The C headers are rendered from here (``ecoacc_types.h``, the ECU's generated header),
the Python reference of the step functions and the HiL plant read the same names.
"""

from __future__ import annotations

from enum import IntFlag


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
    Status.INPUT_INVALID: "invalid flag or non-finite input: fallback command",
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
