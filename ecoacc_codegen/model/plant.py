"""Plant energy model: the ADVISOR motor map in ADVISOR's own loss-table convention.

On the map's grid, the loss is ``L = (1/eta - 1) |T w|`` wherever T != 0 and
w != 0; the zero-torque column and the zero-speed row (placeholders in the data)
are copied from their neighbours. ``L`` is interpolated bilinearly in (w, |T|),
and the electrical power is ``P = T w + L``; a motor at rest with zero torque
draws nothing. (Interpolating eta instead of L gives implausible energies
between grid points at low speed.) Torque is limited by the map's limit curves.
"""

from __future__ import annotations

import csv
from bisect import bisect_right
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from ..config import MotorConfig, VehicleConfig
from ..errors import InputDataError

RPM_TO_RADPS = 2.0 * np.pi / 60.0


@dataclass(frozen=True)
class MotorMap:
    """A motor's efficiency map, its loss table and its torque limits."""

    speed_radps: np.ndarray  # (n_w,) map speeds, ascending, starting at 0
    torque_Nm: np.ndarray  # (n_t,) non-negative map torques |T|, ascending, starting at 0
    efficiency: np.ndarray  # (n_w, n_t) efficiency at (w, |T|) as in the file
    loss_W: np.ndarray  # (n_w, n_t) loss table, placeholders filled
    limit_speed_radps: np.ndarray  # (n_l,) speeds of the limit curve
    limit_motor_Nm: np.ndarray  # (n_l,) max motoring torque (> 0)
    limit_generator_Nm: np.ndarray  # (n_l,) max generating torque (< 0)
    source: str

    def loss_at(self, speed_radps: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
        """Bilinear loss L(w, |T|) in W, clamped to the map's edges."""
        w = np.clip(speed_radps, self.speed_radps[0], self.speed_radps[-1])
        t = np.clip(np.abs(torque_Nm), self.torque_Nm[0], self.torque_Nm[-1])
        w, t = np.broadcast_arrays(w, t)
        ws, ts, loss = self.speed_radps, self.torque_Nm, self.loss_W
        i, j = _cells(ws, w), _cells(ts, t)
        return _bilinear(
            loss[i, j], loss[i, j + 1], loss[i + 1, j], loss[i + 1, j + 1],
            _fraction(ws, i, w), _fraction(ts, j, t),
        )  # fmt: skip

    def electric_power_W(self, speed_radps: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
        """Battery-side power ``T w + L(w, |T|)`` in W; zero at rest with zero torque."""
        w, t = np.broadcast_arrays(np.asarray(speed_radps, float), np.asarray(torque_Nm, float))
        power = t * w + self.loss_at(w, t)
        return np.where((w == 0.0) & (t == 0.0), 0.0, power)

    def electric_power_W_scalar(self, speed_radps: float, torque_Nm: float) -> float:
        """:meth:`electric_power_W` for one point in plain floats, bit for bit the same
        (the simulator calls it ten times per control period: numpy and scipy cost tens of
        microseconds a call on scalars)."""
        if speed_radps == 0.0 and torque_Nm == 0.0:
            return 0.0
        return torque_Nm * speed_radps + self._loss_scalar(speed_radps, torque_Nm)

    def _loss_scalar(self, speed_radps: float, torque_Nm: float) -> float:
        """:meth:`loss_at` for one point in plain floats (the same arithmetic)."""
        ws, ts, loss = self._scalar_tables
        w = min(max(speed_radps, ws[0]), ws[-1])
        t = min(max(abs(torque_Nm), ts[0]), ts[-1])
        i, j = _cell(ws, w), _cell(ts, t)
        return _bilinear(
            loss[i][j], loss[i][j + 1], loss[i + 1][j], loss[i + 1][j + 1],
            _fraction(ws, i, w), _fraction(ts, j, t),
        )  # fmt: skip

    def torque_limits_Nm_scalar(self, speed_radps: float) -> tuple[float, float]:
        """(:meth:`torque_min_Nm`, :meth:`torque_max_Nm`) at one speed, numpy.interp's
        arithmetic in plain floats."""
        xs = self._scalar_limits[0]
        return (
            _interp(speed_radps, xs, self._scalar_limits[2]),
            _interp(speed_radps, xs, self._scalar_limits[1]),
        )

    @cached_property
    def _scalar_tables(self) -> tuple[list[float], list[float], list[list[float]]]:
        return self.speed_radps.tolist(), self.torque_Nm.tolist(), self.loss_W.tolist()

    @cached_property
    def _scalar_limits(self) -> tuple[list[float], list[float], list[float]]:
        return (
            self.limit_speed_radps.tolist(),
            self.limit_motor_Nm.tolist(),
            self.limit_generator_Nm.tolist(),
        )

    def torque_max_Nm(self, speed_radps: np.ndarray) -> np.ndarray:
        """Largest motoring torque at speed ``w`` (linear in the limit table, held at the ends)."""
        return np.interp(speed_radps, self.limit_speed_radps, self.limit_motor_Nm)

    def torque_min_Nm(self, speed_radps: np.ndarray) -> np.ndarray:
        """Largest generating torque (negative) at speed ``w``."""
        return np.interp(speed_radps, self.limit_speed_radps, self.limit_generator_Nm)


@dataclass(frozen=True)
class PlantModel:
    """The vehicle's motor as the plant charges it: wheel force and speed to battery power."""

    vehicle: VehicleConfig
    motor: MotorMap

    def motor_speed_radps(self, speed_mps: np.ndarray) -> np.ndarray:
        return np.asarray(speed_mps) * self.vehicle.gear_ratio / self.vehicle.wheel_radius_m

    def motor_torque_Nm(self, motor_force_N: np.ndarray) -> np.ndarray:
        return np.asarray(motor_force_N) * self.vehicle.wheel_radius_m / self.vehicle.gear_ratio

    def electric_power_W(self, speed_mps: np.ndarray, motor_force_N: np.ndarray) -> np.ndarray:
        """Battery power in W for wheel force ``F_m`` at vehicle speed ``v``."""
        return self.motor.electric_power_W(
            self.motor_speed_radps(speed_mps), self.motor_torque_Nm(motor_force_N)
        )

    def electric_power_W_scalar(self, speed_mps: float, motor_force_N: float) -> float:
        """:meth:`electric_power_W` at one point, in plain floats (bit for bit the same)."""
        veh = self.vehicle
        return self.motor.electric_power_W_scalar(
            speed_mps * veh.gear_ratio / veh.wheel_radius_m,
            motor_force_N * veh.wheel_radius_m / veh.gear_ratio,
        )

    def force_limits_N_scalar(self, speed_mps: float) -> tuple[float, float]:
        """(:meth:`force_min_N`, :meth:`force_max_N`) at one speed, in plain floats."""
        veh = self.vehicle
        low, high = self.motor.torque_limits_Nm_scalar(
            speed_mps * veh.gear_ratio / veh.wheel_radius_m
        )
        return (
            low * veh.gear_ratio / veh.wheel_radius_m,
            high * veh.gear_ratio / veh.wheel_radius_m,
        )

    def force_max_N(self, speed_mps: np.ndarray) -> np.ndarray:
        """Largest motoring wheel force at speed ``v``."""
        w = self.motor_speed_radps(speed_mps)
        return self.motor.torque_max_Nm(w) * self.vehicle.gear_ratio / self.vehicle.wheel_radius_m

    def force_min_N(self, speed_mps: np.ndarray) -> np.ndarray:
        """Largest regenerative wheel force at speed ``v`` (negative)."""
        w = self.motor_speed_radps(speed_mps)
        return self.motor.torque_min_Nm(w) * self.vehicle.gear_ratio / self.vehicle.wheel_radius_m

    @property
    def limit_top_speed_mps(self) -> float | None:
        """The speed where the motoring limit reaches 0 (the motor's speed limit), if any."""
        zero = self.motor.limit_motor_Nm <= 0.0
        if not zero.any():
            return None
        w = float(self.motor.limit_speed_radps[int(np.argmax(zero))])
        return w * self.vehicle.wheel_radius_m / self.vehicle.gear_ratio

    @property
    def speed_max_mps(self) -> float:
        """The highest speed the map covers."""
        return float(
            self.motor.speed_radps[-1] * self.vehicle.wheel_radius_m / self.vehicle.gear_ratio
        )


def load_motor_map(config: MotorConfig, vehicle: VehicleConfig | None = None) -> MotorMap:
    """Read the efficiency map and the torque limits named by the config.

    With the vehicle given, data in an obviously wrong unit (rad/s given as rpm,
    kN m as N m, percent as a fraction) is refused in one line.
    """
    eff_path = _data_path(config.efficiency_map)
    lim_path = _data_path(config.torque_limits)
    rows = _read_numeric_csv(eff_path, ("speed_rpm", "torque_Nm", "efficiency"))
    _check_efficiency_unit(eff_path, rows[:, 2])
    speed_rpm, torque, eff = _grid_from_rows(eff_path, rows)
    limits = _read_numeric_csv(
        lim_path, ("speed_rpm", "max_motor_torque_Nm", "max_generator_torque_Nm")
    )
    _check_limits(lim_path, limits)
    if vehicle is not None:
        _check_units(eff_path, lim_path, speed_rpm, limits, vehicle)
    speed = speed_rpm * RPM_TO_RADPS
    loss = _loss_table(speed, torque, eff, _placeholder_top_row(speed_rpm, limits))
    return MotorMap(
        speed_radps=speed,
        torque_Nm=torque,
        efficiency=eff,
        loss_W=loss,
        limit_speed_radps=limits[:, 0] * RPM_TO_RADPS,
        limit_motor_Nm=limits[:, 1],
        limit_generator_Nm=limits[:, 2],
        source=f"{eff_path} + {lim_path}",
    )


def _cell(grid: list[float], x: float) -> int:
    """The cell ``grid[i] <= x < grid[i + 1]``, the last one for x at the end (as scipy)."""
    return min(max(bisect_right(grid, x) - 1, 0), len(grid) - 2)


def _fraction(grid, i, x):
    """How far ``x`` lies from ``grid[i]`` towards ``grid[i + 1]`` (floats or arrays)."""
    return (x - grid[i]) / (grid[i + 1] - grid[i])


def _bilinear(l00, l01, l10, l11, y0, y1):
    """scipy's 2-D linear RegularGridInterpolator arithmetic, in its order, from the cell's
    corner values and the point's fractions along both axes (floats or arrays)."""
    return l00 * (1 - y0) * (1 - y1) + l01 * (1 - y0) * y1 + l10 * y0 * (1 - y1) + l11 * y0 * y1


def _cells(grid: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:func:`_cell` for an array of points."""
    return np.clip(np.searchsorted(grid, x, side="right") - 1, 0, grid.size - 2)


def _interp(x: float, xs: list[float], ys: list[float]) -> float:
    """numpy.interp at one point, in its own arithmetic (held at both ends)."""
    if x < xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect_right(xs, x) - 1
    if xs[j] == x:
        return ys[j]
    slope = (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])
    return slope * (x - xs[j]) + ys[j]


def _loss_table(
    speed: np.ndarray, torque: np.ndarray, eff: np.ndarray, top_row_placeholder: bool
) -> np.ndarray:
    """ADVISOR's loss table on the (w, |T|) grid, placeholders copied from neighbours:
    the zero-torque column, the zero-speed row and, where the torque limit reaches 0
    at the map's top speed, the top-speed row."""
    w, t = np.meshgrid(speed, torque, indexing="ij")
    with np.errstate(divide="ignore", invalid="ignore"):
        loss = (1.0 / eff - 1.0) * np.abs(t * w)
    loss[:, 0] = loss[:, 1]  # zero-torque column
    loss[0, :] = loss[1, :]  # zero-speed row
    if top_row_placeholder:
        loss[-1, :] = loss[-2, :]
    return loss


def _placeholder_top_row(speed_rpm: np.ndarray, limits: np.ndarray) -> bool:
    """The map's top-speed row is a placeholder where no torque is possible there."""
    at_top = np.interp(speed_rpm[-1], limits[:, 0], limits[:, 1])
    return bool(at_top <= 0.0 and speed_rpm.size > 2)


def _data_path(spec: str) -> Path:
    if spec.startswith("builtin:"):
        name = spec.removeprefix("builtin:")
        path = Path(str(resources.files("ecoacc_codegen") / "data" / "motors" / name))
        if not path.is_file():
            raise InputDataError(f"{spec}: no such built-in motor data file")
        return path
    return Path(spec)


def _read_numeric_csv(path: Path, columns: tuple[str, ...]) -> np.ndarray:
    """The named columns of a CSV file as a float array, one row per data line."""
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            lines = list(csv.reader(handle))
    except OSError as exc:
        raise InputDataError(f"{path}: cannot read motor data: {exc.strerror}") from None
    if not lines:
        raise InputDataError(f"{path}: empty file")
    header = [name.strip() for name in lines[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputDataError(f"{path}:1: missing column(s) {', '.join(missing)}")
    index = [header.index(c) for c in columns]
    values = []
    for line_no, row in enumerate(lines[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        try:
            numbers = [float(row[i]) for i in index]
        except (ValueError, IndexError):
            raise InputDataError(f"{path}:{line_no}: expected numbers in {columns}") from None
        if not np.all(np.isfinite(numbers)):
            raise InputDataError(f"{path}:{line_no}: value is not finite")
        values.append(numbers)
    if len(values) < 2:
        raise InputDataError(f"{path}: needs at least 2 data rows")
    return np.asarray(values)


def _grid_from_rows(path: Path, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed axis, non-negative torque axis and the efficiency grid of a scattered map."""
    speeds = np.unique(rows[:, 0])
    torques = np.unique(np.abs(rows[:, 1]))
    if speeds[0] != 0.0 or torques[0] != 0.0:
        raise InputDataError(f"{path}: the map must include speed 0 and torque 0")
    eff = np.full((speeds.size, torques.size), np.nan)
    i = np.searchsorted(speeds, rows[:, 0])
    j = np.searchsorted(torques, np.abs(rows[:, 1]))
    eff[i, j] = rows[:, 2]
    if not np.allclose(eff[i, j], rows[:, 2]):
        raise InputDataError(f"{path}: the efficiency map must be symmetric in torque")
    if np.isnan(eff).any():
        raise InputDataError(f"{path}: the map is not a full speed x torque grid")
    if np.any((eff[1:, 1:] <= 0.0) | (eff[1:, 1:] > 1.0)):
        raise InputDataError(f"{path}: efficiency must be in (0, 1]")
    return speeds, torques, eff


def _check_limits(path: Path, limits: np.ndarray) -> None:
    """Speeds increase; motoring limits > 0 and generating < 0, except that both may
    reach 0 at the top speed (the last row: the motor's speed limit)."""
    if np.any(np.diff(limits[:, 0]) <= 0):
        raise InputDataError(f"{path}: speed_rpm must increase")
    inner = limits[:-1]
    last_ok = limits[-1, 1] >= 0.0 and limits[-1, 2] <= 0.0
    if np.any(inner[:, 1] <= 0) or np.any(inner[:, 2] >= 0) or not last_ok:
        raise InputDataError(
            f"{path}: motoring limits must be > 0 and generating limits < 0 "
            "(both may be 0 at the top speed, the last row)"
        )


#: Plausibility bounds that tell a wrong unit from an unusual motor.
TOP_SPEED_MIN_MPS = 10.0  # a map that covers less vehicle speed has speeds in rad/s
PEAK_ACCEL_MIN_MPS2 = 0.3  # less peak motor force per mass: torque in kN m
PEAK_ACCEL_MAX_MPS2 = 30.0  # more: torque in N cm or a wrong gear ratio


def _check_efficiency_unit(path: Path, efficiency: np.ndarray) -> None:
    if np.max(efficiency) > 1.0 and np.max(efficiency) <= 100.0:
        raise InputDataError(
            f"{path}: efficiency goes up to {np.max(efficiency):g}: give it as a fraction "
            "(0..1), not in percent"
        )


def _check_units(
    eff_path: Path,
    lim_path: Path,
    speed_rpm: np.ndarray,
    limits: np.ndarray,
    vehicle: VehicleConfig,
) -> None:
    """One line for data that is clearly in another unit than its column says."""
    to_mps = RPM_TO_RADPS * vehicle.wheel_radius_m / vehicle.gear_ratio
    top_mps = speed_rpm[-1] * to_mps
    if top_mps < TOP_SPEED_MIN_MPS:
        raise InputDataError(
            f"{eff_path}: speed_rpm reaches only {speed_rpm[-1]:g}, {top_mps:.1f} m/s of vehicle "
            f"speed with gear_ratio {vehicle.gear_ratio:g}: is it in rad/s? "
            f"({speed_rpm[-1]:g} rad/s = {speed_rpm[-1] / RPM_TO_RADPS:.0f} rpm)"
        )
    peak = float(np.max(limits[:, 1])) * vehicle.gear_ratio / vehicle.wheel_radius_m
    accel = peak / vehicle.mass_kg
    if not PEAK_ACCEL_MIN_MPS2 <= accel <= PEAK_ACCEL_MAX_MPS2:
        raise InputDataError(
            f"{lim_path}: peak motor torque {np.max(limits[:, 1]):g} gives {accel:.3g} m/s^2 "
            f"for a {vehicle.mass_kg:g} kg car: is max_motor_torque_Nm in another unit "
            "(kN m, N cm)?"
        )
