"""Drive cycles: the built-in speed traces and user CSV files.

A drive cycle is a speed trace over time. The built-in cycles ship as package data,
in three roles (declared here once): the evaluation cycles that every figure reports
(``hwfet``, ``us06``, ``wltc3b``, the paper's), the validation cycles on which every
choice made from closed-loop results is made (``udds``, ``nedc``), and the check cycles
that neither reaches (``stopgo``, generated; ``tsdc42648``, recorded). Any other CSV with
the columns ``time_s`` and ``speed_mps`` can be loaded too. Every problem with a user file
raises :class:`~ecoacc_codegen.errors.InputDataError` with a one-line message
``"{path}:{line}: {problem}"`` (or ``"{path}: {problem}"`` when no line applies).
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np

from ecoacc_codegen.errors import EcoAccError, InputDataError

__all__ = [
    "BUILTIN_CYCLES",
    "CHECK_CYCLES",
    "EVALUATION_CYCLES",
    "VALIDATION_CYCLES",
    "DriveCycle",
    "cycle_spec",
    "list_cycles",
    "load_cycle",
    "load_cycle_csv",
    "reversed_cycle",
    "reversed_names",
]

BUILTIN_CYCLES: dict[str, str] = {
    "hwfet": "hwfet.csv",
    "us06": "us06.csv",
    "wltc3b": "wltc_class3b.csv",
    "udds": "udds.csv",
    "nedc": "nedc.csv",
    "stopgo": "stopgo.csv",
    "tsdc42648": "tsdc_trip_42648.csv",
}
"""Public name of each built-in cycle -> its file under ``ecoacc_codegen/data/cycles``."""

EVALUATION_CYCLES: tuple[str, ...] = ("hwfet", "us06", "wltc3b")
"""The paper's cycles: every reported figure; no choice is made on them."""
VALIDATION_CYCLES: tuple[str, ...] = ("udds", "nedc")
"""Where a choice made from closed-loop results is made (the ``[validation]`` default),
beside the candidate's own training cycles driven backwards (:func:`reversed_cycle`)."""
CHECK_CYCLES: tuple[str, ...] = ("stopgo", "tsdc42648")
"""Generated or recorded apart from both: a check that a controller holds off them."""

TIME_COLUMN = "time_s"
SPEED_COLUMN = "speed_mps"
_REQUIRED_COLUMNS = (TIME_COLUMN, SPEED_COLUMN)
_GRID_TOLERANCE_S = 1e-9
_BUILTIN_SOURCE = "builtin:"  # a built-in cycle's source: builtin:NAME
REVERSED_PREFIX = "reversed:"  # reversed:NAME, a cycle driven backwards in time


@dataclass(frozen=True, eq=False)
class DriveCycle:
    """A speed trace: ``speed_mps[i]`` is the speed at ``time_s[i]``.

    The arrays are stored as read-only float64 copies. Equality is identity
    (arrays make field-wise ``==`` ambiguous).
    """

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    source: str

    def __post_init__(self) -> None:
        for field in ("time_s", "speed_mps"):
            array = np.array(getattr(self, field), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, field, array)
        self._check_invariants()

    def _check_invariants(self) -> None:
        t, v = self.time_s, self.speed_mps
        if t.ndim != 1 or v.shape != t.shape:
            self._fail(f"time_s {t.shape} and speed_mps {v.shape} must be 1-D and equally long")
        if t.size < 2:
            self._fail(f"needs at least 2 points, has {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            self._fail("time_s and speed_mps must be finite")
        if np.any(np.diff(t) <= 0):
            self._fail("time_s must be strictly increasing")
        if np.any(v < 0):
            self._fail(f"speed_mps must be >= 0, minimum is {v.min():g}")

    def _fail(self, problem: str) -> None:
        raise InputDataError(f"cycle '{self.name}': {problem}")

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, in seconds."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def distance_m(self) -> float:
        """Distance driven: trapezoidal integral of speed over time, in metres."""
        t, v = self.time_s, self.speed_mps
        return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))

    def _is_uniform(self, time_step_s: float) -> bool:
        """Whether every sample interval equals ``time_step_s`` (within 1e-9 s)."""
        return bool(np.all(np.abs(np.diff(self.time_s) - time_step_s) <= _GRID_TOLERANCE_S))

    def resample(self, time_step_s: float) -> DriveCycle:
        """Linearly interpolate onto the grid ``t0, t0 + dt, ...`` up to the last time.

        The last time is kept when it lies on the grid (within 1e-9 s). A cycle
        already sampled uniformly at ``time_step_s`` is returned unchanged.
        """
        dt = float(time_step_s)
        if not (math.isfinite(dt) and dt > 0):
            self._fail(f"resample time step must be a positive number of seconds, got {dt!r}")
        if self._is_uniform(dt):
            return self
        t0, t_end = float(self.time_s[0]), float(self.time_s[-1])
        steps = math.floor((t_end - t0 + _GRID_TOLERANCE_S) / dt)
        if steps < 1:
            self._fail(f"resample time step {dt:g} s is longer than the cycle ({t_end - t0:g} s)")
        grid = t0 + dt * np.arange(steps + 1, dtype=np.float64)
        if abs(grid[-1] - t_end) <= _GRID_TOLERANCE_S:
            grid[-1] = t_end
        speed = np.interp(grid, self.time_s, self.speed_mps)
        return DriveCycle(name=self.name, time_s=grid, speed_mps=speed, source=self.source)

    def speed_at(self, t_s: float | np.ndarray) -> float | np.ndarray:
        """Speed at ``t_s`` by linear interpolation.

        Before the start the first speed is held, after the end the last one.
        A scalar time gives a ``float``, an array gives an array.
        """
        speed = np.interp(t_s, self.time_s, self.speed_mps)
        return float(speed) if np.ndim(speed) == 0 else speed


def list_cycles() -> list[str]:
    """Names of the built-in cycles, sorted."""
    return sorted(BUILTIN_CYCLES)


def load_cycle(name_or_path: str | os.PathLike[str]) -> DriveCycle:
    """Load a built-in cycle by name (case-insensitive) or a user CSV by path;
    ``reversed:NAME`` is that cycle driven backwards in time (:func:`reversed_cycle`)."""
    if isinstance(name_or_path, str):
        key = name_or_path.strip().lower()
        if key.startswith(REVERSED_PREFIX):
            return reversed_cycle(load_cycle(name_or_path.strip()[len(REVERSED_PREFIX) :]))
        if key in BUILTIN_CYCLES:
            return _load_builtin(key)
    path = Path(name_or_path)
    if not path.exists():
        builtins = ", ".join(list_cycles())
        raise InputDataError(
            f"unknown cycle {os.fspath(name_or_path)!r}: "
            f"not a built-in ({builtins}) and no such file"
        )
    return load_cycle_csv(path)


def reversed_cycle(cycle: DriveCycle) -> DriveCycle:
    """``cycle``'s speeds in reverse order on its own time grid: the same speeds, stops and
    distance, each acceleration a deceleration (a perturbed copy of a training cycle)."""
    return DriveCycle(
        name=f"{REVERSED_PREFIX}{cycle.name}",
        time_s=cycle.time_s,
        speed_mps=cycle.speed_mps[::-1],
        source=f"{REVERSED_PREFIX}{cycle.source}",
    )


def reversed_names(names: Iterable[str]) -> tuple[str, ...]:
    """``reversed:NAME`` for each of ``names``."""
    return tuple(f"{REVERSED_PREFIX}{name}" for name in names)


def cycle_spec(cycle: DriveCycle) -> str:
    """What :func:`load_cycle` loads ``cycle`` again from, in any working directory: a
    built-in's name, a user file's absolute path (``reversed:`` before a reversed one's)."""
    return _spec_of_source(cycle.source)


def _spec_of_source(source: str) -> str:
    if source.startswith(REVERSED_PREFIX):
        return REVERSED_PREFIX + _spec_of_source(source.removeprefix(REVERSED_PREFIX))
    return source.removeprefix(_BUILTIN_SOURCE)


def load_cycle_csv(path: str | os.PathLike[str]) -> DriveCycle:
    """Load a user CSV with the columns ``time_s`` and ``speed_mps``.

    Extra columns are ignored, column order is free and blank lines are skipped.
    The cycle is named after the file's stem; its source is the absolute path.
    """
    path = Path(path)
    label = os.fspath(path)
    text = _read_text(path, label)
    time_s, speed_mps = _parse_cycle_csv(io.StringIO(text, newline=""), label)
    return DriveCycle(
        name=path.stem, time_s=time_s, speed_mps=speed_mps, source=str(path.resolve())
    )


def _load_builtin(name: str) -> DriveCycle:
    resource = files("ecoacc_codegen") / "data" / "cycles" / BUILTIN_CYCLES[name]
    source = f"{_BUILTIN_SOURCE}{name}"
    text = resource.read_text(encoding="utf-8-sig")
    time_s, speed_mps = _parse_cycle_csv(io.StringIO(text, newline=""), source)
    return DriveCycle(name=name, time_s=time_s, speed_mps=speed_mps, source=source)


def _error(label: str, line: int | None, problem: str) -> InputDataError:
    where = label if line is None else f"{label}:{line}"
    return InputDataError(f"{where}: {problem}")


def _read_text(path: Path, label: str) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise _error(label, None, "no such file") from None
    except IsADirectoryError:
        raise _error(label, None, "is a directory, not a CSV file") from None
    except PermissionError:
        raise _error(label, None, "cannot read the file: permission denied") from None
    except UnicodeDecodeError as exc:
        raise _error(label, None, f"not a UTF-8 text file (byte {exc.start})") from None
    except OSError as exc:
        raise _error(label, None, f"cannot read the file: {exc.strerror or exc}") from None


def _is_blank(row: list[str]) -> bool:
    return all(not field.strip() for field in row)


def _parse_cycle_csv(lines: Iterable[str], label: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse CSV text into (time, speed) arrays; ``label`` names the file in errors."""
    reader = csv.reader(lines)
    try:
        rows = [(reader.line_num, row) for row in reader if not _is_blank(row)]
    except csv.Error as exc:
        raise _error(label, reader.line_num, f"malformed CSV: {exc}") from None
    if not rows:
        raise _error(label, None, f"empty file: expected a header '{TIME_COLUMN},{SPEED_COLUMN}'")
    header_line, header = rows[0]
    columns = _column_indices(label, header_line, header)
    data = rows[1:]
    if not data:
        raise _error(label, None, "no data rows after the header")
    if len(data) < 2:
        raise _error(label, data[0][0], "only 1 data row; a drive cycle needs at least 2")
    return _parse_rows(label, data, len(header), columns)


def _column_indices(label: str, line: int, header: list[str]) -> tuple[int, int]:
    names = [name.strip() for name in header]
    for name in _REQUIRED_COLUMNS:
        if names.count(name) > 1:
            raise _error(label, line, f"column {name!r} appears more than once in the header")
    missing = [name for name in _REQUIRED_COLUMNS if name not in names]
    if missing:
        which = ", ".join(repr(name) for name in missing)
        has = ", ".join(repr(name) for name in names)
        plural = "s" if len(missing) > 1 else ""
        raise _error(label, line, f"missing column{plural} {which}; the header has: {has}")
    return names.index(TIME_COLUMN), names.index(SPEED_COLUMN)


def _parse_rows(
    label: str, rows: list[tuple[int, list[str]]], width: int, columns: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    time_col, speed_col = columns
    times: list[float] = []
    speeds: list[float] = []
    previous = ""
    for line, row in rows:
        if len(row) != width:
            raise _error(label, line, f"expected {width} fields as in the header, found {len(row)}")
        t_text, v_text = row[time_col].strip(), row[speed_col].strip()
        t = _parse_number(label, line, TIME_COLUMN, t_text)
        v = _parse_number(label, line, SPEED_COLUMN, v_text)
        if v < 0:
            raise _error(label, line, f"{SPEED_COLUMN} is negative: {v_text}")
        if times and t <= times[-1]:
            raise _error(label, line, f"{TIME_COLUMN} not increasing: {t_text} after {previous}")
        times.append(t)
        speeds.append(v + 0.0)  # turns -0.0 into 0.0
        previous = t_text
    return np.array(times, dtype=np.float64), np.array(speeds, dtype=np.float64)


def _parse_number(label: str, line: int, column: str, text: str) -> float:
    if not text:
        raise _error(label, line, f"column {column!r}: empty value, expected a number")
    try:
        value = float(text)
    except ValueError:
        raise _error(label, line, f"column {column!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise _error(label, line, f"column {column!r}: value {text!r} is NaN or infinite")
    return value


def select_training_cycles(
    names: Sequence[str], mode: str, evaluated: str | None = None
) -> tuple[str, ...]:
    """A training set: ``names``; minus the evaluated cycle in ``leave-one-out`` mode, the
    evaluated cycle alone in ``per-cycle`` mode (the paper's one agent per scenario)."""
    chosen = tuple(names)
    if mode == "per-cycle" and evaluated is not None:
        return (evaluated,)
    if mode == "leave-one-out" and evaluated is not None:
        chosen = tuple(n for n in chosen if n != evaluated)
        if not chosen:
            raise EcoAccError(f"leave-one-out leaves no training cycle for '{evaluated}'")
    return chosen
