"""The front car's next speeds as the look-ahead controllers predict them.

``[dp] front_predictor`` chooses the kind.

Every predictor here is linear in the front speed's last differences:

    v_f(t+h) = v_f(t) + sum_j c[h-1, j] (v_f(t-j) - v_f(t-j-1)),   h = 1 .. H, j = 0 .. p-1,

clipped to [0, v_max]; before ``p + 1`` samples are known the missing ones repeat the
first (a difference of 0). The kinds differ in their coefficients:

- ``linear``: the last two samples extrapolated, ``c = [[1], [2], ...]`` (the paper's);
- ``hold``: the front speed held, ``c = 0``;
- ``damped``: the last difference times a factor per step ahead, ``c[h-1, 0] = k_h``,
  fitted by least squares to the training cycles;
- ``regression``: the last :data:`REGRESSION_DIFFERENCES` differences, least squares per
  step ahead on the training cycles.

The fitted kinds are fitted on the front speeds of the training cycles resampled at the
control step (the data the DP table's chain is fitted to), so leave-one-out training
leaves the evaluated cycle out of the predictor too. The fit is deterministic (numpy's
least squares). DP-II and ADP-Forward call :func:`front_predictor`; an exported C step
needs only the coefficients and the last ``p + 1`` front speeds.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..config import FRONT_PREDICTORS, Config
from ..cycles import load_cycle
from ..errors import EcoAccError

#: Front-speed differences the ``regression`` predictor reads.
REGRESSION_DIFFERENCES = 4
#: The kinds fitted to the training cycles (the others are fixed).
FITTED_PREDICTORS = ("damped", "regression")


@dataclass(frozen=True)
class FrontSpeedPredictor:
    """Coefficients ``c`` (steps ahead, differences) of the linear front-speed predictor."""

    kind: str
    coefficients: np.ndarray  # (H, p)
    train_cycles: tuple[str, ...] = ()

    @property
    def horizon_steps(self) -> int:
        return int(self.coefficients.shape[0])

    @property
    def differences(self) -> int:
        return int(self.coefficients.shape[1])

    def predict(self, history_mps: Sequence[float], speed_max_mps: float) -> np.ndarray:
        """(v_f now, v_f 1 .. H steps ahead) from the front speeds so far, newest last."""
        vf = float(history_mps[-1])
        diffs = recent_differences(history_mps, self.differences)
        ahead = [vf + _dot(row, diffs) for row in self.coefficients]
        return np.clip(np.array([vf, *ahead]), 0.0, speed_max_mps)


def _dot(coefficients: np.ndarray, diffs: np.ndarray) -> float:
    """``sum_j c_j d_j`` summed left to right (one term: exactly ``c_0 d_0``)."""
    total = float(coefficients[0]) * float(diffs[0])
    for c, d in zip(coefficients[1:], diffs[1:], strict=True):
        total += float(c) * float(d)
    return total


def remember(
    history_mps: list[float], front_mps: float, predictor: FrontSpeedPredictor
) -> list[float]:
    """The history with ``front_mps`` appended, kept to the samples ``predictor`` reads."""
    return [*history_mps, front_mps][-(predictor.differences + 1) :]


def recent_differences(history_mps: Sequence[float], count: int) -> np.ndarray:
    """The last ``count`` differences, newest first; the first sample repeats before the
    history starts (a difference of 0)."""
    speeds = np.asarray(history_mps, dtype=float)[-(count + 1) :]
    if speeds.size < count + 1:
        speeds = np.concatenate([np.full(count + 1 - speeds.size, speeds[0]), speeds])
    return (speeds[1:] - speeds[:-1])[::-1]


def linear_predictor(horizon_steps: int) -> FrontSpeedPredictor:
    """The last two samples extrapolated (the default)."""
    coefficients = np.arange(1, horizon_steps + 1, dtype=float)[:, None]
    return FrontSpeedPredictor("linear", coefficients)


def hold_predictor(horizon_steps: int) -> FrontSpeedPredictor:
    """The front speed held."""
    return FrontSpeedPredictor("hold", np.zeros((horizon_steps, 1)))


def fit_predictor(
    kind: str, speeds_mps: Sequence[np.ndarray], horizon_steps: int, names: tuple[str, ...] = ()
) -> FrontSpeedPredictor:
    """Least-squares coefficients of a fitted kind on front-speed traces (one per cycle)."""
    p = 1 if kind == "damped" else REGRESSION_DIFFERENCES
    features, targets = training_pairs(speeds_mps, p, horizon_steps)
    if features.shape[0] <= p:
        raise EcoAccError(f"front predictor '{kind}': too few samples to fit on {names}")
    solution, *_ = np.linalg.lstsq(features, targets, rcond=None)  # (p, H)
    return FrontSpeedPredictor(kind, np.ascontiguousarray(solution.T), names)


def training_pairs(
    speeds_mps: Sequence[np.ndarray], differences: int, horizon_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """(last ``differences`` differences newest first (n, p); v(t+h) - v(t) (n, H)) at every
    t of every trace with a full history and horizon."""
    rows, targets = [], []
    for speed in speeds_mps:
        v = np.asarray(speed, dtype=float)
        t = np.arange(differences, v.size - horizon_steps)
        if t.size == 0:
            continue
        d = np.diff(v)  # d[i] = v[i+1] - v[i]
        rows.append(np.stack([d[t - 1 - j] for j in range(differences)], axis=1))
        targets.append(np.stack([v[t + h] - v[t] for h in range(1, horizon_steps + 1)], axis=1))
    if not rows:
        return np.zeros((0, differences)), np.zeros((0, horizon_steps))
    return np.concatenate(rows), np.concatenate(targets)


def front_predictor(
    config: Config, train_cycles: Sequence[str], horizon_steps: int
) -> FrontSpeedPredictor:
    """The ``[dp] front_predictor`` for ``horizon_steps`` steps ahead, fitted (where it is
    fitted) on ``train_cycles`` at the control step."""
    kind = config.dp.front_predictor
    if kind not in FRONT_PREDICTORS:
        raise EcoAccError(f"unknown front predictor '{kind}' (known: {FRONT_PREDICTORS})")
    if kind == "linear":
        return linear_predictor(horizon_steps)
    if kind == "hold":
        return hold_predictor(horizon_steps)
    return _fitted(kind, tuple(train_cycles), config.simulation.time_step_s, horizon_steps)


@functools.lru_cache(maxsize=32)
def _fitted(
    kind: str, train_cycles: tuple[str, ...], time_step_s: float, horizon_steps: int
) -> FrontSpeedPredictor:
    speeds = [load_cycle(name).resample(time_step_s).speed_mps for name in train_cycles]
    return fit_predictor(kind, speeds, horizon_steps, train_cycles)
