"""The trip protocol's front profile and its end condition (docs/design.md, "Protocols").

Under the trip protocol the front car drives the trace, then stays parked. A trace that
ends in motion (its last speed at or above :data:`AT_REST_MPS`) is extended first: the
front car brakes to rest at ``[simulation] trip_end_decel_mps2`` after the trace's end.
Every place that builds the trip's front profile (the simulator, the front car's own run,
the oracle DP, the RL environment, the HiL plant through the simulator) calls
:func:`trip_front_profile`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..cycles import DriveCycle

_log = logging.getLogger(__name__)

#: "At rest" for the trip's end: below 1 cm/s. A continuous controller can balance the rolling
#: resistance at a creep (a DDPG clone sat at 0.0001 m/s, 5.8 m behind the parked car, for the
#: whole time-out); a wheel-speed sensor reads 0 far above this. A trace whose last speed is
#: below it ends at rest (the front car parks at once).
AT_REST_MPS = 0.01


def trip_done(speed_mps: float, gap_m: float, stop_gap_m: float) -> bool:
    """The trip protocol's end: the host at rest, at most ``stop_gap_m`` behind."""
    return speed_mps < AT_REST_MPS and 0.0 < gap_m <= stop_gap_m


@dataclass(frozen=True)
class TripEndBraking:
    """How the front car comes to rest after a trace that ends in motion."""

    speed_mps: float  # the trace's last speed
    decel_mps2: float

    @property
    def duration_s(self) -> float:
        return self.speed_mps / self.decel_mps2

    @property
    def distance_m(self) -> float:
        return self.speed_mps**2 / (2.0 * self.decel_mps2)

    def describe(self, name: str) -> str:
        """One line: the trace's last speed and what the trip protocol does after it."""
        return (
            f"cycle '{name}' ends at {self.speed_mps:.1f} m/s, not at rest: under the trip "
            f"protocol the front car then brakes at {self.decel_mps2:g} m/s² to rest "
            f"({self.duration_s:.1f} s, {self.distance_m:.0f} m) and stays parked"
        )


def trip_end_braking(trace: DriveCycle, decel_mps2: float) -> TripEndBraking | None:
    """The braking after the trace's end (None where the trace ends at rest)."""
    last = float(trace.speed_mps[-1])
    return TripEndBraking(last, decel_mps2) if last >= AT_REST_MPS else None


def trip_front_profile(trace: DriveCycle, time_step_s: float, decel_mps2: float) -> DriveCycle:
    """The front car's speed at every step of a trip: ``trace`` resampled at ``time_step_s``,
    then, where it ends in motion, ``decel_mps2`` down to 0 (the last sample is 0). Parked
    (0) after the returned profile's end. A trace that ends at rest is returned resampled,
    unchanged."""
    trace = trace.resample(time_step_s)
    braking = trip_end_braking(trace, decel_mps2)
    if braking is None:
        return trace
    steps = math.ceil(braking.speed_mps / (decel_mps2 * time_step_s))
    ramp = np.arange(1, steps + 1, dtype=np.float64)
    tail_speed = np.maximum(braking.speed_mps - decel_mps2 * time_step_s * ramp, 0.0)
    tail_time = float(trace.time_s[-1]) + time_step_s * ramp
    return DriveCycle(
        name=trace.name,
        time_s=np.concatenate([trace.time_s, tail_time]),
        speed_mps=np.concatenate([trace.speed_mps, tail_speed]),
        source=trace.source,
    )


def warn_trip_end(trace: DriveCycle, decel_mps2: float) -> None:
    """Log one warning line where a trace ends in motion (the trip protocol extends it)."""
    braking = trip_end_braking(trace, decel_mps2)
    if braking is not None:
        _log.warning(braking.describe(trace.name))
