"""A synthetic urban stop-and-go trace, generated apart from every standard cycle.

The shipped ``stopgo`` cycle is :func:`stop_and_go_speeds` with its defaults, written by
``ecoacc cycles --stop-and-go FILE``: phases of standstill, acceleration, cruise
with small speed changes, and deceleration to a stop or to a crawl, drawn from a seeded
random generator. It checks a controller on traffic that no training, validation or
evaluation cycle contains.
"""

from __future__ import annotations

import numpy as np

#: Seed and duration of the shipped ``stopgo`` trace.
STOP_AND_GO_SEED = 2026
STOP_AND_GO_DURATION_S = 900


def stop_and_go_speeds(
    seed: int = STOP_AND_GO_SEED,
    duration_s: int = STOP_AND_GO_DURATION_S,
    top_speed_mps: float = 14.0,
) -> np.ndarray:
    """Speeds at 1 Hz, from rest to rest: ``duration_s + 1`` samples (0.1 mm/s resolution)."""
    rng = np.random.default_rng(seed)
    speeds = [0.0]
    while len(speeds) < duration_s - 60:
        speeds += [0.0] * int(rng.integers(4, 25))  # standstill at a light or in a queue
        cruise = float(rng.uniform(4.0, top_speed_mps))
        speeds += _ramp(speeds[-1], cruise, float(rng.uniform(0.6, 1.6)))
        for _ in range(int(rng.integers(1, 4))):  # creeping with the traffic
            speeds += [speeds[-1]] * int(rng.integers(3, 15))
            if rng.random() < 0.6:  # slows to a crawl and picks up again
                crawl = float(rng.uniform(1.0, 0.5 * speeds[-1] + 1.0))
                speeds += _ramp(speeds[-1], crawl, float(rng.uniform(0.6, 1.8)))
                speeds += [crawl] * int(rng.integers(0, 6))
                speeds += _ramp(crawl, cruise, float(rng.uniform(0.6, 1.6)))
        speeds += _ramp(speeds[-1], 0.0, float(rng.uniform(0.8, 2.0)))
    speeds = speeds[: duration_s - 10]
    speeds += _ramp(speeds[-1], 0.0, 1.5)  # a last stop if the draw ended on the move
    speeds += [0.0] * (duration_s + 1 - len(speeds))
    return np.round(np.array(speeds[: duration_s + 1]), 4)


def _ramp(from_mps: float, to_mps: float, accel_mps2: float) -> list[float]:
    """The 1 Hz samples after ``from_mps`` on the way to ``to_mps`` at ``accel_mps2``."""
    steps = max(int(np.ceil(abs(to_mps - from_mps) / accel_mps2)), 1)
    return list(np.linspace(from_mps, to_mps, steps + 1)[1:])
