"""The plant side of the HiL link: the controller as a policy behind a CAN bus (or not).

Both policies plug into the ordinary simulator (:func:`ecoacc_codegen.simulation.simulate`),
so the HiL run, the SIL run and ``ecoacc evaluate`` share one plant loop and one set
of metrics; through ``act_measured`` (the target's validity as the state frame's ``Valid``)
they plug into the scenario runner the same way (:mod:`.scenario`):

- :class:`BusPolicy` sends each observation as an EcoAccState frame and waits for the
  EcoAccCommand that answers it (matching ``StateCounter``); faults are injected here.
- :class:`SilPolicy` runs the same exported C step function in-process (ctypes) on the
  same quantised values, the reference the bus run must agree with.

Reactions of the plant, each counted: a command frame that the E2E Profile 1 check does
not pass (bad CRC, repeated counter, a counter jump beyond the allowed delta, the frames of
the resynchronisation after one, wrong length; ``can/e2e.py``) or with an unknown ID is
dropped; one answering an older
state frame is stale and dropped; when no command arrives by the deadline the plant
applies the ECU's latest fallback frame of this period if there is one, else the command
the ECU planned for this period (EcoAccCommandPlan: its commands for the two periods after
each state, on predicted states; packetized predictive control), else it holds the last
command (a deadline miss either way).

Against an external ECU (``first_command_wait_s``) the first period repeats its state
frame, one per period, until a command answers one; if none does within that time the run
fails with :class:`NoAnswerError` (those repeats are counted as ``wait_frames``, not as
deadline misses).
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import can
import numpy as np

from ..can.e2e import P01_COUNTER_MODULO, E2EReceiver
from ..can.layout import (
    COMMAND_MESSAGE,
    ECU_STATUS_FALLBACK,
    PLAN_MESSAGE,
    STATE_MESSAGE,
    CanLayout,
    CommandValues,
    StateValues,
)
from ..errors import EcoAccError
from ..simulation.policy import Action, MotorBrake, Observation

FAULT_KINDS = ("drop", "crc", "repeat", "skip", "unknown", "length", "delay", "kill")


@dataclass(frozen=True)
class FaultPlan:
    """What ``--inject`` asks for: probabilities per state frame, ECU delays, a kill."""

    drop: float = 0.0  # share of frames lost (state frames not sent, commands not seen)
    crc: float = 0.0  # share of state frames sent with a corrupted CRC
    repeat: float = 0.0  # share sent with the previous alive counter
    skip: float = 0.0  # share sent with the counter advanced beyond the allowed jump
    unknown: float = 0.0  # share followed by a frame with an unknown ID
    length: float = 0.0  # share followed by a 5-byte EcoAccState frame
    delay_every: int = 0  # the ECU holds every N-th command back ...
    delay_ms: int = 0  # ... for this long (past the deadline)
    kill_at_step: int | None = None  # the ECU is killed here and restarted
    seed: int = 0

    @classmethod
    def parse(cls, text: str | None) -> FaultPlan:
        """``drop=0.05,crc=0.01,repeat=0.01,skip=0.01,unknown=0.01,length=0.01,delay=50:700,kill=300``"""
        if not text:
            return cls()
        values: dict[str, Any] = {}
        for item in text.split(","):
            name, _, value = item.strip().partition("=")
            if name not in FAULT_KINDS and name != "seed":
                raise EcoAccError(
                    f"--inject: unknown fault '{name}' (known: {', '.join(FAULT_KINDS)})"
                )
            try:
                if name == "delay":
                    every, _, ms = value.partition(":")
                    values["delay_every"], values["delay_ms"] = int(every), int(ms)
                elif name == "kill":
                    values["kill_at_step"] = int(value)
                elif name == "seed":
                    values["seed"] = int(value)
                else:
                    share = float(value)
                    if not 0.0 <= share <= 1.0:
                        raise ValueError
                    values[name] = share
            except ValueError:
                raise EcoAccError(f"--inject: bad value in '{item}'") from None
        return cls(**values)


@dataclass
class LinkStats:
    """What the plant saw on the bus."""

    frames_tx: int = 0
    frames_rx: int = 0
    latencies_s: list[float] = field(default_factory=list)
    deadline_misses: int = 0
    dropped: Counter = field(default_factory=Counter)  # plant-side reasons for command frames
    injected: Counter = field(default_factory=Counter)
    fallback_frames: int = 0
    fallback_steps: int = 0  # control periods driven on the ECU's fallback command
    plan_frames: int = 0  # command plans accepted
    plan_steps: int = 0  # control periods driven on a planned command (the command missing)
    held_steps: int = 0  # control periods that held the last command (no command, no plan)
    commands: list[tuple[float, float]] = field(default_factory=list)  # (F_m, F_b) per step
    #: per step, what drove it: command, fallback (the ECU's), plan or held
    sources: list[str] = field(default_factory=list)
    wait_frames: int = 0  # external ECU: state frames sent before the first command answered

    def latency_ms(self) -> dict[str, float | None]:
        if not self.latencies_s:
            return {"median": None, "p99": None, "max": None}
        ms = np.asarray(self.latencies_s) * 1e3
        return {
            "median": float(statistics.median(ms)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()),
        }


class NoAnswerError(EcoAccError):
    """No controller answered the plant's state frames in time (external ECU)."""


class BusPolicy:
    """The ECU behind a python-can bus, as a simulator policy (lock-step or real-time)."""

    def __init__(
        self,
        name: str,
        bus: Any,
        layout: CanLayout,
        deadline_s: float,
        period_s: float | None = None,
        faults: FaultPlan | None = None,
        listener: Callable[[Any], None] | None = None,
        on_step: Callable[[int], None] | None = None,
        first_command_wait_s: float | None = None,
        bus_name: str = "the bus",
    ) -> None:
        self.name = name
        self.first_command_wait_s, self.bus_name = first_command_wait_s, bus_name
        self.bus, self.layout = bus, layout
        self.deadline_s, self.period_s = deadline_s, period_s
        self.faults = faults or FaultPlan()
        self.listener = listener
        self.on_step = on_step
        self.stats = LinkStats()
        self._rng = np.random.default_rng(self.faults.seed)
        self._rx = E2EReceiver(layout.e2e[COMMAND_MESSAGE])
        self._rx_plan = E2EReceiver(layout.e2e[PLAN_MESSAGE])
        self._counter = 0
        self._step = 0
        self._last = MotorBrake(0.0, 0.0)
        self._next_period: float | None = None
        self._sent: dict[int, int] = {}  # alive counter -> the step whose state carried it
        self._plan: dict[int, tuple[int, MotorBrake]] = {}  # step -> (origin step, command)

    def reset(self) -> None:
        self._counter, self._step = 0, 0
        self._last = MotorBrake(0.0, 0.0)
        self._rx.reset()
        self._rx_plan.reset()
        self._next_period = None
        self._sent.clear()
        self._plan.clear()

    def act(self, obs: Observation) -> Action:
        return self.act_measured(obs, True)

    def act_measured(self, obs: Observation, valid: bool) -> Action:
        """One control period; ``valid`` goes out as the state frame's Valid signal (False:
        the target is not valid, e.g. a scenario's dropout)."""
        if self.on_step is not None:
            self.on_step(self._step)
        self._step += 1
        self._wait_for_period()
        command = self._exchange(obs, valid)
        if self._step == 1 and self.first_command_wait_s is not None:
            command = self._await_first_command(obs, valid, command)
        entry = self._plan.pop(self._step, None)
        planned = entry[1] if entry is not None else None
        self._plan = {k: v for k, v in self._plan.items() if k > self._step}
        if command is not None:
            self._last = MotorBrake(command.motor_force_N, command.brake_force_N)
            source = "fallback" if command.status & ECU_STATUS_FALLBACK else "command"
        elif planned is not None:  # the command went missing: what the ECU planned for now
            self._last = planned
            self.stats.plan_steps += 1
            source = "plan"
        else:
            self.stats.held_steps += 1
            source = "held"
        self.stats.sources.append(source)
        self.stats.commands.append((self._last.motor_force_N, self._last.brake_force_N))
        return self._last

    def _exchange(self, obs: Observation, valid: bool) -> CommandValues | None:
        """One state frame out, its command (or the ECU's fallback, or None) back."""
        counter = self._counter
        self._counter = (self._counter + 1) % P01_COUNTER_MODULO
        state = StateValues(obs.gap_m, obs.speed_mps, obs.front_speed_mps, int(valid), counter)
        self._sent[counter] = self._step
        # wall clock, the base of the received frames' kernel timestamps: the receive loop
        # times itself from those instead of reading the clock (under user-mode Linux a
        # clock read is a system call of tens of microseconds)
        sent_at = time.time()
        self._send_state(state, sent_at)
        return self._receive(counter, sent_at)

    def _await_first_command(
        self, obs: Observation, valid: bool, command: CommandValues | None
    ) -> CommandValues:
        """External ECU: the first state again every period until a command answers it."""
        assert self.first_command_wait_s is not None
        end = time.monotonic() + self.first_command_wait_s
        while command is None or command.status & ECU_STATUS_FALLBACK:
            # an unanswered frame while waiting is no deadline miss of the run
            self.stats.deadline_misses -= 1
            self.stats.fallback_steps -= command is not None
            self.stats.wait_frames += 1
            if time.monotonic() >= end:
                raise NoAnswerError(
                    f"no valid EcoAccCommand on {self.bus_name} within "
                    f"{self.first_command_wait_s:g} s: is the ECU running? "
                    f"({self.stats.wait_frames} EcoAccState frames sent, "
                    f"{self.stats.frames_rx} frames received)"
                )
            self._wait_for_period()
            command = self._exchange(obs, valid)
        return command

    # -- sending, with the injected faults ---------------------------------------------
    def _send_state(self, state: StateValues, sent_at: float) -> None:
        f, rng = self.faults, self._rng
        if not self._lost():  # a lost state: the ECU sees the counter jump next time
            self._send(self.layout.state.frame_id, self._faulty_payload(state), sent_at)
        if f.unknown and rng.random() < f.unknown:
            self._send(0x7F0, bytes(8), sent_at)
            self.stats.injected["unknown"] += 1
        if f.length and rng.random() < f.length:
            self._send(self.layout.state.frame_id, self.layout.encode_state(state)[:5], sent_at)
            self.stats.injected["length"] += 1

    def _lost(self) -> bool:
        """Whether the injected frame loss takes this frame (counted)."""
        if self.faults.drop and self._rng.random() < self.faults.drop:
            self.stats.injected["drop"] += 1
            return True
        return False

    def _faulty_payload(self, state: StateValues) -> bytes:
        """The state frame as sent: at most one counter fault, then maybe a bad CRC."""
        f, rng = self.faults, self._rng
        sent = state
        if f.repeat and rng.random() < f.repeat:
            # a stuck counter: this frame repeats the last one's, the next continues normally
            sent = replace(state, counter=(state.counter - 1) % P01_COUNTER_MODULO)
            self._counter = state.counter
            self.stats.injected["repeat"] += 1
        elif f.skip and rng.random() < f.skip:
            # a jump one beyond what the ECU's E2E check allows (a smaller one reads as loss)
            jump = self.layout.e2e[STATE_MESSAGE].max_delta_counter_init + 2
            sent = replace(state, counter=(state.counter + jump - 1) % P01_COUNTER_MODULO)
            self._counter = (state.counter + jump) % P01_COUNTER_MODULO  # continues from it
            self.stats.injected["skip"] += 1
        payload = bytearray(self.layout.encode_state(sent))
        if f.crc and rng.random() < f.crc:
            payload[0] ^= 0x5A
            self.stats.injected["crc"] += 1
        return bytes(payload)

    def _send(self, arbitration_id: int, data: bytes, sent_at: float) -> None:
        msg = can.Message(
            arbitration_id=arbitration_id, data=data, is_extended_id=False, is_rx=False
        )
        self.bus.send(msg)
        self.stats.frames_tx += 1
        if self.listener is not None:
            msg.timestamp = sent_at
            self.listener(msg)

    # -- receiving ----------------------------------------------------------------------
    def _receive(self, counter: int, sent_at: float) -> CommandValues | None:
        fallback: CommandValues | None = None
        remaining = self.deadline_s
        while remaining > 0.0:
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                break
            # a frame queued before the state went out counts as arriving now
            elapsed = max(msg.timestamp - sent_at, 0.0)
            remaining = self.deadline_s - elapsed
            self.stats.frames_rx += 1
            if self.listener is not None:
                # received by the plant (SocketCAN calls every frame made on this host,
                # vcan's included, a sent one)
                msg.is_rx = True
                self.listener(msg)
            if msg.arbitration_id == self.layout.plan.frame_id and not msg.is_remote_frame:
                self._accept_plan(msg)
                continue
            command = self._accept(msg)
            if command is None:
                continue
            if command.status & ECU_STATUS_FALLBACK:
                self.stats.fallback_frames += 1
                fallback = command
                continue
            if command.state_counter != counter:
                self.stats.dropped["stale"] += 1
                continue
            if self._lost():
                continue
            self.stats.latencies_s.append(elapsed)
            return command
        self.stats.deadline_misses += 1
        if fallback is not None:
            self.stats.fallback_steps += 1
        return fallback

    def _accept(self, msg: Any) -> CommandValues | None:
        if msg.arbitration_id != self.layout.command.frame_id or msg.is_remote_frame:
            self.stats.dropped["unknown_id"] += 1
            return None
        verdict = self._rx.check(bytes(msg.data))
        if not verdict.usable:
            self.stats.dropped[verdict.value] += 1
            return None
        return self.layout.decode_command(bytes(msg.data))

    def _accept_plan(self, msg: Any) -> None:
        """A plan covers the two steps after the state it answers; a newer plan wins.

        Its E2E check must pass: lost plans within the allowed counter jump are no reason to
        distrust the next one; a bad CRC, a wrong length, a repeated counter or a larger
        jump (and the resynchronisation after it) drop it."""
        if self._lost():
            return
        verdict = self._rx_plan.check(bytes(msg.data))
        if not verdict.usable:
            self.stats.dropped[f"plan_{verdict.value}"] += 1
            return
        plan = self.layout.decode_plan(bytes(msg.data))
        origin = self._sent.get(plan.state_counter)
        if origin is None:
            self.stats.dropped["plan_unknown_state"] += 1
            return
        self.stats.plan_frames += 1
        for ahead, (motor, brake) in enumerate(plan.commands, start=1):
            known = self._plan.get(origin + ahead)
            if known is None or known[0] < origin:  # a plan from a later state wins
                self._plan[origin + ahead] = (origin, MotorBrake(motor, brake))

    def _wait_for_period(self) -> None:
        """Real-time mode: every state frame leaves at a fixed period."""
        if self.period_s is None:
            return
        now = time.monotonic()
        if self._next_period is None:
            self._next_period = now
        if self._next_period > now:
            time.sleep(self._next_period - now)
        self._next_period += self.period_s


class SilPolicy:
    """The exported C step function in-process, on the values the bus would carry."""

    def __init__(self, name: str, step_function: Any, layout: CanLayout) -> None:
        self.name = name
        self.step_function, self.layout = step_function, layout
        self.commands: list[tuple[float, float]] = []

    def reset(self) -> None:
        self.step_function.reset()
        self.commands = []

    def act(self, obs: Observation) -> Action:
        return self.act_measured(obs, True)

    def act_measured(self, obs: Observation, valid: bool) -> Action:
        s = self.layout.quantise_state(
            StateValues(obs.gap_m, obs.speed_mps, obs.front_speed_mps, int(valid))
        )
        motor, brake, status = self.step_function.step(
            s.gap_m, s.speed_mps, s.front_speed_mps, s.valid
        )
        c = self.layout.quantise_command(CommandValues(motor, brake, status))
        self.commands.append((c.motor_force_N, c.brake_force_N))
        return MotorBrake(c.motor_force_N, c.brake_force_N)
