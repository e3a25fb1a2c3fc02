"""A scenario's timeline on the control grid: the events, the front car and the measurement.

Shared by every loop that drives a scenario (the software loop of :mod:`.runner`, and the
HiL plant over CAN, which runs that loop with the controller behind the bus). Each control
step :meth:`Timeline.sense` applies the events due (a cut-in or cut-out replaces the front
car, a brake event makes it brake, a dropout makes the target not valid for its duration),
takes the true gap to the actual front car and makes the measurement (bias, seeded Gaussian
noise, the measurement delay, the target's validity); :meth:`Timeline.advance` moves the
front car on by one step. The verdicts of :mod:`.avoidability` are kept per event.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..model import Models
from ..simulation.policy import net_force_bounds_N
from .avoidability import (
    brake_avoidable,
    combine_verdicts,
    cut_in_avoidable,
    standstill_margin_holds,
)
from .spec import GRID_TOLERANCE_S, Event, Scenario


@dataclass
class FrontCar:
    """The car ahead: its position (the host starts at 0) and how it drives."""

    position_m: float
    speed_mps: float
    mode: str = "trace"  # "trace" (the trace plus offset), "constant" or "brake"
    offset_mps: float = 0.0  # mode "trace": its speed is the trace's plus this
    decel_mps2: float = 0.0  # mode "brake"
    floor_mps: float = 0.0  # mode "brake": down to this speed, then held

    def advance(self, trace_next_mps: float, dt_s: float) -> None:
        """One control step: the new speed and the distance driven (exact for braking)."""
        v = self.speed_mps
        if self.mode == "brake":
            nxt = max(v - self.decel_mps2 * dt_s, self.floor_mps)
            t_brake = (v - nxt) / self.decel_mps2
            self.position_m += 0.5 * (v + nxt) * t_brake + nxt * (dt_s - t_brake)
        else:
            nxt = self.speed_mps if self.mode == "constant" else trace_next_mps + self.offset_mps
            nxt = max(nxt, 0.0)
            self.position_m += 0.5 * (v + nxt) * dt_s
        self.speed_mps = nxt


class Measurement:
    """Bias, seeded noise and the measurement delay (whole steps)."""

    def __init__(self, scenario: Scenario, delay_steps: int) -> None:
        self.noise = scenario.noise
        self.rng = np.random.default_rng(self.noise.seed)
        self.queue: deque[tuple[float, float, bool]] = deque(maxlen=delay_steps + 1)
        self.last = (math.nan, math.nan)

    def measure(
        self, gap_m: float, front_speed_mps: float, valid: bool
    ) -> tuple[float, float, bool]:
        """What the controller sees this step: (gap, front speed, valid); an invalid sample
        repeats the last valid values."""
        n = self.noise
        e_gap, e_speed = self.rng.standard_normal(2)  # drawn every step: one stream per seed
        if valid:
            speed = front_speed_mps + n.front_speed_bias_mps + n.front_speed_std_mps * e_speed
            self.last = (gap_m + n.gap_bias_m + n.gap_std_m * e_gap, max(speed, 0.0))
        self.queue.append((*self.last, valid))
        return self.queue[0]


@dataclass(frozen=True)
class Sample:
    """One control step's truth (nan: no car ahead) and what the controller is told."""

    gap_m: float
    front_speed_mps: float
    measured_gap_m: float
    measured_front_speed_mps: float
    valid: bool


class Timeline:
    """The events of ``scenario`` on its trace resampled to ``dt_s``, step by step."""

    def __init__(
        self,
        scenario: Scenario,
        models: Models,
        dt_s: float,
        initial_gap_m: float,
        margin_m: float = 0.0,
    ):
        """``margin_m``: the gap the controllers keep to a standing car as they measure it
        (the safety check's standstill gap), against which a gap bias is judged."""
        self.scenario, self.models, self.dt_s = scenario, models, dt_s
        self.margin_m = margin_m
        self.trace = scenario.trace.resample(dt_s)
        meas_steps, _ = scenario.delay_steps(dt_s)
        self.measurement = Measurement(scenario, meas_steps)
        self.front: FrontCar | None = FrontCar(initial_gap_m, float(self.trace.speed_mps[0]))
        self.dropout_until_s = -math.inf
        self.pending = list(scenario.events)
        self.verdicts: list[bool | None] = []

    @property
    def steps(self) -> int:
        """The samples of the resampled trace."""
        return int(self.trace.time_s.size)

    def time_s(self, k: int) -> float:
        return float(self.trace.time_s[k])

    def sense(self, k: int, host_x_m: float, host_v_mps: float) -> Sample:
        """Step ``k``: the events due applied, the truth and the measurement."""
        t = self.time_s(k)
        t0 = float(self.trace.time_s[0])
        while self.pending and self.pending[0].time_s <= t - t0 + GRID_TOLERANCE_S:
            event = self.pending.pop(0)
            if event.kind == "dropout":
                self.dropout_until_s = t + event.duration_s
                continue
            self.front, verdict = apply_event(
                event, self.front, host_x_m, host_v_mps, float(self.trace.speed_mps[k]), self.models
            )
            self.verdicts.append(self._with_sensor_margin(verdict))
        front = self.front
        gap = front.position_m - host_x_m if front is not None else math.nan
        vf = front.speed_mps if front is not None else math.nan
        truly_valid = front is not None and t + GRID_TOLERANCE_S >= self.dropout_until_s
        m_gap, m_vf, valid = self.measurement.measure(gap, vf, truly_valid)
        return Sample(gap, vf, m_gap, m_vf, valid)

    def _with_sensor_margin(self, verdict: bool | None) -> bool | None:
        """An event's verdict, False where it leaves a standing car ahead and the gap reads
        long by at least the margin the controllers keep (:func:`standstill_margin_holds`)."""
        front = self.front
        stops = front is not None and (
            front.speed_mps <= 0.0 or (front.mode == "brake" and front.floor_mps <= 0.0)
        )
        if stops and not standstill_margin_holds(self.scenario.noise.gap_bias_m, self.margin_m):
            return False
        return verdict

    def advance(self, k: int) -> None:
        """The front car from step ``k`` to ``k + 1``."""
        if self.front is not None:
            nxt = float(self.trace.speed_mps[min(k + 1, self.steps - 1)])
            self.front.advance(nxt, self.dt_s)

    def avoidable(self) -> bool | None:
        """The scenario's verdict from the events applied so far."""
        return combine_verdicts(self.verdicts)


def apply_event(
    event: Event,
    front: FrontCar | None,
    host_x_m: float,
    host_v_mps: float,
    trace_now_mps: float,
    models: Models,
) -> tuple[FrontCar | None, bool | None]:
    """The front car after a cut-in, cut-out or brake event, and whether the physics lets
    the host avoid a collision from here (None: unknown)."""
    if event.kind == "brake":
        if front is None:
            return None, True
        front.mode, front.decel_mps2 = "brake", event.decel_mps2
        front.floor_mps = min(event.to_speed_mps, front.speed_mps)
        gap = front.position_m - host_x_m
        verdict = brake_avoidable(
            gap,
            host_v_mps,
            front.speed_mps,
            event.decel_mps2,
            front.floor_mps,
            hardest_decel_mps2(models, host_v_mps),
        )
        return front, verdict
    if event.kind == "cut_out" and event.gap_m is None:
        return None, True
    speed = float(event.speed_mps)
    if event.ttc_s is not None:
        closing = host_v_mps - speed
        gap = event.ttc_s * (closing if closing > 0.0 else host_v_mps)
    else:
        gap = float(event.gap_m)
    car = FrontCar(host_x_m + gap, speed, "constant" if event.then == "constant" else "trace")
    car.offset_mps = speed - trace_now_mps
    return car, cut_in_avoidable(gap, host_v_mps, speed)


def hardest_decel_mps2(models: Models, speed_mps: float) -> float:
    """The car's hardest deceleration at a speed: its lowest net force over its mass."""
    low_N, _ = net_force_bounds_N(models, speed_mps)
    return -low_N / models.vehicle.mass_kg
