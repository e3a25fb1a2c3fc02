"""Whether the physics lets the host avoid a collision after an event (not the run's result).

- A cut-in (or the next car after a cut-out): EU implementing regulation 2022/1426, Annex III,
  the smallest TTC at which a cut-in counts as avoidable, against the relative speed
  (/work/shared/reference/acc-limits.md). Between 10 and 60 km/h it is interpolated; below
  10 km/h the first segment is extrapolated (down to 0 s); above 60 km/h the table says
  nothing and the verdict is unknown (``None``).
- The front car braking: whether the host, braking at its hardest deceleration from the
  event on (no reaction time), keeps the gap above 0 while the front car brakes as told.
- A gap that reads long by more than the margin a controller keeps to it at standstill
  (the profile's ``standstill_gap_m`` plus the safety check's ``safety_gap_error_m``): a stop
  behind a standing car is then not avoidable for a controller that keeps its margin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: EU 2022/1426 Annex III: relative speed [km/h] -> smallest avoidable cut-in TTC [s].
EU_CUT_IN_RELATIVE_SPEED_KMH = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
EU_CUT_IN_TTC_S = (0.48, 0.71, 0.94, 1.18, 1.41, 1.64)
#: Slack on the table's end (a speed given in m/s carries rounding), km/h.
KMH_TOLERANCE = 1e-9
#: Samples of the braking check's time grid.
BRAKE_CHECK_SAMPLES = 4001


def smallest_avoidable_ttc_s(relative_speed_mps: float) -> float | None:
    """The EU table's smallest avoidable TTC at a relative speed (None: above 60 km/h)."""
    kmh = 3.6 * relative_speed_mps
    speeds, ttcs = EU_CUT_IN_RELATIVE_SPEED_KMH, EU_CUT_IN_TTC_S
    if kmh > speeds[-1] + KMH_TOLERANCE:
        return None
    if kmh < speeds[0]:
        slope = (ttcs[1] - ttcs[0]) / (speeds[1] - speeds[0])
        return max(ttcs[0] - slope * (speeds[0] - kmh), 0.0)
    return float(np.interp(min(kmh, speeds[-1]), speeds, ttcs))


def cut_in_avoidable(gap_m: float, host_speed_mps: float, car_speed_mps: float) -> bool | None:
    """A car cutting in at ``gap_m`` with ``car_speed_mps``: avoidable by the EU table
    (True when the host is not faster; None above the table's 60 km/h)."""
    closing = host_speed_mps - car_speed_mps
    if closing <= 0.0:
        return True
    limit = smallest_avoidable_ttc_s(closing)
    return None if limit is None else gap_m / closing >= limit


def _braking_distance_m(
    t_s: np.ndarray, speed_mps: float, decel_mps2: float, floor_mps: float
) -> np.ndarray:
    """Distance covered by ``t_s`` braking from ``speed_mps`` at ``decel_mps2`` down to
    ``floor_mps``, then holding it."""
    t_end = (speed_mps - floor_mps) / decel_mps2
    braking = np.minimum(t_s, t_end)
    distance = speed_mps * braking - 0.5 * decel_mps2 * braking**2
    return distance + floor_mps * np.maximum(t_s - t_end, 0.0)


def brake_avoidable(
    gap_m: float,
    host_speed_mps: float,
    front_speed_mps: float,
    front_decel_mps2: float,
    front_floor_mps: float,
    host_decel_mps2: float,
) -> bool:
    """Whether the host braking at ``host_decel_mps2`` from now on keeps a gap > 0 behind a
    front car braking at ``front_decel_mps2`` down to ``front_floor_mps``."""
    if gap_m <= 0.0:
        return False
    if host_decel_mps2 <= 0.0 or not math.isfinite(host_decel_mps2):
        return host_speed_mps <= front_floor_mps
    horizon = max(host_speed_mps / host_decel_mps2, front_speed_mps / front_decel_mps2)
    t = np.linspace(0.0, horizon + 1.0, BRAKE_CHECK_SAMPLES)
    front = _braking_distance_m(t, front_speed_mps, front_decel_mps2, front_floor_mps)
    host = _braking_distance_m(t, host_speed_mps, host_decel_mps2, 0.0)
    return bool(np.min(gap_m + front - host) > 0.0)


def standstill_margin_holds(gap_bias_m: float, margin_m: float) -> bool:
    """Whether a host stopped ``margin_m`` behind a standing car, as its sensor reads the
    gap, is still behind it: no bias, or one below the margin."""
    return gap_bias_m <= 0.0 or gap_bias_m < margin_m


def combine_verdicts(verdicts: Sequence[bool | None]) -> bool | None:
    """A scenario's verdict from its events': unavoidable if any is, else unknown if any
    is, else avoidable (no event: avoidable)."""
    if any(v is False for v in verdicts):
        return False
    return None if any(v is None for v in verdicts) else True
