"""The CAN layout of the HiL link, from hil/ecoacc.dbc (the single source), with cantools.

Physical values are quantised by rounding to the nearest raw step (C's ``round``:
half away from zero), clamped to the signal's range, exactly as the generated C does
(cantools' C generator with ``use_round``, ecu/ecu_main.c); cantools packs the raw
values into the frame and the E2E Profile 1 counter and CRC (e2e.py, configured by each
message's E2E attributes in the DBC) are filled in last.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cantools

from .. import step_api
from ..errors import EcoAccError
from ..resources import dbc_path
from ..step_api import COMMAND_MESSAGE, PLAN_MESSAGE, STATE_MESSAGE, Status, StepSignal
from .e2e import P01_COUNTER_MODULO, P01Config, config_from_dbc, protect

#: ECU status bit (beside the step function's ECOACC_STATUS_* bits): in fallback
ECU_STATUS_FALLBACK = int(Status.FALLBACK)


@dataclass(frozen=True)
class StateValues:
    gap_m: float
    speed_mps: float
    front_speed_mps: float
    valid: int
    counter: int = 0


@dataclass(frozen=True)
class CommandValues:
    motor_force_N: float
    brake_force_N: float
    status: int
    counter: int = 0
    state_counter: int = 0


@dataclass(frozen=True)
class PlanValues:
    """The ECU's commands for the next two periods, ``(F_m, F_b)`` each, from one state."""

    commands: tuple[tuple[float, float], tuple[float, float]]
    counter: int = 0
    state_counter: int = 0


class CanLayout:
    """Encode and decode the HiL messages (raw-value rounding, E2E protection)."""

    def __init__(self, dbc: str | Path | None = None) -> None:
        path = Path(dbc) if dbc else dbc_path()
        if not path.is_file():
            raise EcoAccError(f"{path}: DBC file not found")
        try:
            self.db = cantools.database.load_file(str(path))
        except Exception as exc:  # cantools raises several parser error types
            raise EcoAccError(f"{path}: not a valid DBC file ({exc})") from exc
        self.path = path
        self.state = self._message(STATE_MESSAGE)
        self.command = self._message(COMMAND_MESSAGE)
        self.plan = self._message(PLAN_MESSAGE)
        #: each message's E2E Profile 1 configuration, from its DBC attributes
        self.e2e: dict[str, P01Config] = {
            m.name: config_from_dbc(m, str(path)) for m in (self.state, self.command, self.plan)
        }

    def _message(self, name: str):
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise EcoAccError(f"{self.path}: no message {name}") from None

    @cached_property
    def sha256(self) -> str:
        return hashlib.sha256(self.path.read_bytes()).hexdigest()

    # -- the step's signals (step_api.STEP_SIGNALS) ----------------------------------------
    def signals(self, message) -> tuple[StepSignal, ...]:
        """The step signals this message carries, in the table's order."""
        return tuple(s for s in step_api.STEP_SIGNALS if s.can_message == message.name)

    def _encode_signals(self, message, values) -> dict[str, int]:
        """Raw values of the step signals: real ones rounded and clamped, integers masked."""
        raw = {}
        for s in self.signals(message):
            value = getattr(values, s.name)
            if s.is_real:
                raw[s.can_signal] = raw_value(message, s.can_signal, value)
            else:
                raw[s.can_signal] = int(value) & raw_range(message, s.can_signal)[1]
        return raw

    def _decode_signals(self, message, raw) -> dict[str, float | int]:
        return {
            s.name: (
                physical(message, s.can_signal, raw[s.can_signal])
                if s.is_real
                else int(raw[s.can_signal])
            )
            for s in self.signals(message)
        }

    # -- state: plant -> ECU ------------------------------------------------------------
    def encode_state(self, s: StateValues) -> bytes:
        counter = s.counter % P01_COUNTER_MODULO
        raw = {"Crc": 0, "AliveCounter": counter, **self._encode_signals(self.state, s)}
        return protect(self.e2e[STATE_MESSAGE], self.state.encode(raw, scaling=False), counter)

    def decode_state(self, data: bytes) -> StateValues:
        raw = self.state.decode(data, scaling=False)
        values = self._decode_signals(self.state, raw)
        return StateValues(**values, counter=int(raw["AliveCounter"]))  # type: ignore[arg-type]

    def quantise_state(self, s: StateValues) -> StateValues:
        """What the ECU decodes from this state (the SIL applies the same rounding)."""
        return self.decode_state(self.encode_state(s))

    # -- command: ECU -> plant ----------------------------------------------------------
    def encode_command(self, c: CommandValues) -> bytes:
        counter = c.counter % P01_COUNTER_MODULO
        raw = {
            "Crc": 0,
            "AliveCounter": counter,
            **self._encode_signals(self.command, c),
            "StateCounter": c.state_counter % P01_COUNTER_MODULO,
        }
        return protect(self.e2e[COMMAND_MESSAGE], self.command.encode(raw, scaling=False), counter)

    def decode_command(self, data: bytes) -> CommandValues:
        raw = self.command.decode(data, scaling=False)
        return CommandValues(
            **self._decode_signals(self.command, raw),  # type: ignore[arg-type]
            counter=int(raw["AliveCounter"]),
            state_counter=int(raw["StateCounter"]),
        )

    def quantise_command(self, c: CommandValues) -> CommandValues:
        return self.decode_command(self.encode_command(c))

    # -- command plan: ECU -> plant ------------------------------------------------------
    def plan_signals(self) -> tuple[StepSignal, ...]:
        """The outputs each plan slot k carries as ``<can_signal>k``: the real commands."""
        return tuple(s for s in self.signals(self.command) if s.is_real)

    def encode_plan(self, p: PlanValues) -> bytes:
        modulo = P01_COUNTER_MODULO
        raw = {
            "Crc": 0,
            "AliveCounter": p.counter % modulo,
            "StateCounter": p.state_counter % modulo,
        }
        for k, command in enumerate(p.commands, start=1):
            for s, value in zip(self.plan_signals(), command, strict=True):
                raw[f"{s.can_signal}{k}"] = raw_value(self.plan, f"{s.can_signal}{k}", value)
        return protect(
            self.e2e[PLAN_MESSAGE], self.plan.encode(raw, scaling=False), p.counter % modulo
        )

    def decode_plan(self, data: bytes) -> PlanValues:
        raw = self.plan.decode(data, scaling=False)
        commands = tuple(
            tuple(
                physical(self.plan, f"{s.can_signal}{k}", raw[f"{s.can_signal}{k}"])
                for s in self.plan_signals()
            )
            for k in range(1, step_api.PLAN_STEPS + 1)
        )
        return PlanValues(commands, int(raw["AliveCounter"]), int(raw["StateCounter"]))  # type: ignore[arg-type]

    def signal_scales(self) -> dict[str, float]:
        """``<Message>_<Signal>`` -> scale, for the C templates."""
        return {
            f"{m.name}_{s.name}": float(s.scale)
            for m in (self.state, self.command, self.plan)
            for s in m.signals
        }


def raw_range(message, signal: str) -> tuple[int, int]:
    sig = message.get_signal_by_name(signal)
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def raw_value(message, signal: str, value: float) -> int:
    """Round to the nearest raw step, clamp to the raw range (non-finite: 0)."""
    sig = message.get_signal_by_name(signal)
    low, high = raw_range(message, signal)
    if not math.isfinite(value):
        return 0
    raw = c_round((value - sig.offset) / sig.scale)
    return int(min(max(raw, low), high))


def c_round(x: float) -> int:
    """C's round(): half away from zero, exact (cantools' generated C encodes with it)."""
    whole = math.floor(abs(x))
    if abs(x) - whole >= 0.5:  # exact: both are doubles within a factor 2
        whole += 1
    return int(math.copysign(whole, x))


def physical(message, signal: str, raw: int) -> float:
    sig = message.get_signal_by_name(signal)
    return float(raw) * float(sig.scale) + float(sig.offset)
