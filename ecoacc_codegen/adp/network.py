"""The ADP value network (paper section V-B): an MLP fitted to the DP-Backward table.

Inputs are the state (gap, host speed, front speed) scaled to [-1, 1] over the
table's axes; the outputs are the value, standardised over the feasible
states, and a feasibility logit. The infeasible region is handled by masked
training with a separate feasibility test: the value head is fitted only on
feasible states (DP value below ``feasible_value_cap`` of the infeasible cost:
above it, a state's value is dominated by the infeasibility barrier), and the
feasibility head is a classifier of that mask trained on every grid point. The
controller treats a state as infeasible where the logit is negative.

The look-ahead ranks candidate states by *differences* of the value a few metres and
m/s apart, which a fit to the values alone gets wrong by as much as the differences
themselves (hold-out RMSE ~180 kJ against ~50 kJ between neighbouring grid points). So
the loss also matches the table's differences between neighbouring grid points along the
gap and the host speed (a Sobolev-style term, ``[adp] slope_loss_weight``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..config import AdpConfig
from ..dp.moves import INFEASIBLE_COST_J
from ..dp.table import ValueTable
from ..progress import progress_bar

ACTIVATION_MODULES = {"sigmoid": nn.Sigmoid, "tanh": nn.Tanh, "relu": nn.ReLU}
#: Weight of the feasibility classifier's loss beside the value loss.
FEASIBILITY_LOSS_WEIGHT = 0.1
#: The slope term's errors are measured in this standardised value step (about 50 kJ on
#: the default table, the mean difference between neighbouring speeds).
SLOPE_SCALE = 0.02
#: Neighbours whose values differ by more than this (standardised; about 500 kJ) sit on
#: the infeasibility barrier's flank: left to the value and feasibility terms.
SLOPE_MAX_STEP = 0.2


class PhysicalValueNet(nn.Module):
    """MLP with its normalisation inside: physical state in, (value in J, logit) out."""

    def __init__(
        self,
        config: AdpConfig,
        input_offset: np.ndarray,
        input_scale: np.ndarray,
        value_mean_J: float,
        value_std_J: float,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for _ in range(config.hidden_layers):
            layers += [
                nn.Linear(width, config.hidden_units),
                ACTIVATION_MODULES[config.activation](),
            ]
            width = config.hidden_units
        layers.append(nn.Linear(width, 2))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("input_offset", torch.tensor(input_offset, dtype=torch.float32))
        self.register_buffer("input_scale", torch.tensor(input_scale, dtype=torch.float32))
        self.register_buffer("output_scale", torch.tensor([value_std_J, 1.0]))
        self.register_buffer("output_offset", torch.tensor([value_mean_J, 0.0]))

    def normalised(self, state: torch.Tensor) -> torch.Tensor:
        """The MLP on physical states, outputs still standardised (for training)."""
        return self.mlp((state - self.input_offset) * self.input_scale)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """(N, 3) gap m, speed m/s, front speed m/s -> (N, 2) value J, feasibility logit."""
        return self.normalised(state) * self.output_scale + self.output_offset


@dataclass
class TrainingReport:
    """How the fit went: losses per epoch and the held-out errors."""

    epochs: int
    seconds: float
    train_loss: list[float] = field(default_factory=list)
    holdout_loss: list[float] = field(default_factory=list)
    holdout_rrmse: float = float("nan")
    holdout_rmse_J: float = float("nan")
    holdout_feasibility_accuracy: float = float("nan")
    train_points: int = 0
    holdout_points: int = 0


@dataclass(frozen=True)
class _Dataset:
    states: torch.Tensor  # (n, 3) physical
    target: torch.Tensor  # (n,) standardised value
    feasible: torch.Tensor  # (n,) 0/1
    value_J: np.ndarray  # (n,)
    shape: tuple[int, int, int]  # (gap, speed, front speed) grid points, row-major


def table_dataset(table: ValueTable, value_cap_J: float) -> tuple[_Dataset, float, float]:
    """Every grid point of the table, with its standardised value and its feasibility."""
    d, v, f = np.meshgrid(*(a.points for a in table.axes), indexing="ij")
    states = np.stack([d.ravel(), v.ravel(), f.ravel()], axis=1)
    value = table.value_J.ravel()
    feasible = table.feasible.ravel() & (value < value_cap_J)
    mean, std = float(value[feasible].mean()), float(value[feasible].std())
    data = _Dataset(
        torch.tensor(states, dtype=torch.float32),
        torch.tensor((value - mean) / std, dtype=torch.float32),
        torch.tensor(feasible, dtype=torch.float32),
        value,
        table.value_J.shape,
    )
    return data, mean, std


def _loss(
    net: PhysicalValueNet, data: _Dataset, rows: torch.Tensor, slope_weight: float
) -> torch.Tensor:
    out = net.normalised(data.states[rows])
    mask = data.feasible[rows]
    value_loss = ((out[:, 0] - data.target[rows]) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)
    feasibility_loss = nn.functional.binary_cross_entropy_with_logits(out[:, 1], mask)
    loss = value_loss + FEASIBILITY_LOSS_WEIGHT * feasibility_loss
    if slope_weight > 0.0:
        loss = loss + slope_weight * _slope_loss(net, data, rows)
    return loss


def _slope_loss(net: PhysicalValueNet, data: _Dataset, rows: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the differences to the next grid point along the speed, plus
    the same along the gap (feasible pairs off the barrier's flank), in SLOPE_SCALE."""
    n_gap, n_speed, n_front = data.shape
    speed_index = (rows // n_front) % n_speed
    gap_index = rows // (n_speed * n_front)
    total = torch.zeros(())
    for stride, has_next in (
        (n_front, speed_index < n_speed - 1),
        (n_speed * n_front, gap_index < n_gap - 1),
    ):
        here = rows[has_next]
        there = here + stride
        step = data.target[there] - data.target[here]
        pairs = data.feasible[here] * data.feasible[there] * (step.abs() < SLOPE_MAX_STEP).float()
        fitted = net.normalised(data.states[there])[:, 0] - net.normalised(data.states[here])[:, 0]
        error = ((fitted - step) / SLOPE_SCALE) ** 2
        total = total + (error * pairs).sum() / pairs.sum().clamp(min=1.0)
    return total


def train_value_network(
    table: ValueTable, config: AdpConfig, progress: bool = True
) -> tuple[PhysicalValueNet, TrainingReport]:
    """Fit the network to the table (seeded: the same inputs give the same weights)."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    data, mean, std = table_dataset(table, config.feasible_value_cap * INFEASIBLE_COST_J)
    lows = np.array([a.min for a in table.axes])
    highs = np.array([a.max for a in table.axes])
    net = PhysicalValueNet(config, (lows + highs) / 2, 2.0 / (highs - lows), mean, std)
    order = torch.randperm(len(data.target), generator=generator)
    n_hold = round(config.holdout_fraction * len(order))
    hold, train = order[:n_hold], order[n_hold:]
    steps_per_epoch = (len(train) + config.batch_size - 1) // config.batch_size
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate / 10)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=config.learning_rate, total_steps=config.epochs * steps_per_epoch
    )
    report = TrainingReport(config.epochs, 0.0, train_points=len(train), holdout_points=n_hold)
    slope = config.slope_loss_weight
    start = time.perf_counter()
    for _ in progress_bar(
        range(config.epochs), desc="ADP value network", unit="epoch", disable=not progress
    ):
        shuffled = train[torch.randperm(len(train), generator=generator)]
        total = 0.0
        for i in range(0, len(shuffled), config.batch_size):
            loss = _loss(net, data, shuffled[i : i + config.batch_size], slope)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item()
        report.train_loss.append(total / steps_per_epoch)
        with torch.no_grad():
            report.holdout_loss.append(float(_loss(net, data, hold, slope)) if n_hold else 0.0)
    report.seconds = time.perf_counter() - start
    _holdout_errors(net, data, hold, report)
    return net, report


def _holdout_errors(
    net: PhysicalValueNet, data: _Dataset, hold: torch.Tensor, report: TrainingReport
) -> None:
    if len(hold) == 0:
        return
    with torch.no_grad():
        out = net(data.states[hold]).numpy()
    mask = data.feasible[hold].numpy() > 0.5
    truth = data.value_J[hold.numpy()][mask]
    error = out[mask, 0] - truth
    report.holdout_rmse_J = float(np.sqrt(np.mean(error**2)))
    report.holdout_rrmse = report.holdout_rmse_J / float(np.sqrt(np.mean(truth**2)))
    report.holdout_feasibility_accuracy = float(np.mean((out[:, 1] > 0) == mask))
