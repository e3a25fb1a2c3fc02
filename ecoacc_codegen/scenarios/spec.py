"""Scenario files: a front-car trace with timed events and a measurement model (TOML).

A scenario is driven on a cycle (a built-in name or a CSV path) or on a constant-speed
trace, and adds timed events (``cut_in``, ``cut_out``, ``brake``, ``dropout``), measurement
noise and bias, and measurement and actuator delays; docs/scenarios.md describes the
format. Every problem is one :class:`~..errors.ConfigError` line naming the file and key.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..cycles import DriveCycle, load_cycle
from ..errors import ConfigError, EcoAccError
from ..resources import data_dir

#: Radar-like measurement noise, the defaults of an empty ``[noise]`` table (an assumption,
#: docs/scenarios.md): range about 0.25 m (1 sigma), range rate about 0.1 m/s.
RADAR_GAP_STD_M = 0.25
RADAR_FRONT_SPEED_STD_MPS = 0.1
#: How far a time may lie off the control grid and still count as on it.
GRID_TOLERANCE_S = 1e-9
#: A constant-speed trace's samples (the runner resamples to the control step).
TRACE_SAMPLE_S = 1.0

EVENT_KINDS = ("cut_in", "cut_out", "brake", "dropout")
#: How a car that cuts in (or appears after a cut-out) drives on: at its entry speed, or
#: following the trace's speed changes from its entry speed on.
THEN_MODES = ("constant", "trace")


@dataclass(frozen=True)
class Event:
    """One timed event (the fields that do not apply to its kind are ``None``)."""

    kind: str
    time_s: float
    gap_m: float | None = None  # cut_in, cut_out: the new car's gap
    ttc_s: float | None = None  # cut_in: the gap as a time-to-collision instead
    speed_mps: float | None = None  # cut_in, cut_out: the new car's speed
    then: str = "constant"  # cut_in, cut_out: how the new car drives on
    decel_mps2: float | None = None  # brake
    to_speed_mps: float = 0.0  # brake: down to this speed (0: a stop)
    duration_s: float | None = None  # dropout


@dataclass(frozen=True)
class Noise:
    """Gaussian measurement noise (std) and bias on the gap and the front speed, seeded."""

    gap_std_m: float = 0.0
    front_speed_std_mps: float = 0.0
    gap_bias_m: float = 0.0
    front_speed_bias_mps: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Scenario:
    """A scenario file, checked: its trace, start, events, noise and delays."""

    name: str
    source: str  # the file (for error lines)
    trace: DriveCycle
    description: str = ""
    initial_gap_m: float | None = None  # None: [simulation] initial_gap_m
    initial_speed_mps: float | None = None  # None: the trace's first speed
    events: tuple[Event, ...] = ()
    noise: Noise = Noise()
    measurement_delay_s: float = 0.0
    actuator_delay_s: float = 0.0

    def delay_steps(self, dt_s: float) -> tuple[int, int]:
        """(measurement, actuator) delays in whole control steps of ``dt_s``."""
        measurement = _whole_steps(
            self.source, "measurement_delay_s", self.measurement_delay_s, dt_s
        )
        actuator = _whole_steps(self.source, "actuator_delay_s", self.actuator_delay_s, dt_s)
        return measurement, actuator


def _whole_steps(source: str, key: str, value_s: float, dt_s: float) -> int:
    steps = round(value_s / dt_s)
    if abs(steps * dt_s - value_s) > GRID_TOLERANCE_S:
        raise ConfigError(
            f"{source}: '{key}' must be a whole number of control steps of {dt_s:g} s, "
            f"got {value_s:g}"
        )
    return steps


# --- reading ---------------------------------------------------------------------

_TOP_KEYS = (
    "name",
    "description",
    "cycle",
    "trace",
    "initial_gap_m",
    "initial_speed_mps",
    "noise",
    "measurement_delay_s",
    "actuator_delay_s",
    "event",
)
_EVENT_KEYS = {
    "cut_in": ("kind", "time_s", "gap_m", "ttc_s", "speed_mps", "then"),
    "cut_out": ("kind", "time_s", "gap_m", "speed_mps", "then"),
    "brake": ("kind", "time_s", "decel_mps2", "to_speed_mps"),
    "dropout": ("kind", "time_s", "duration_s"),
}


def shipped_scenarios() -> list[Path]:
    """The scenario files shipped with the package, sorted by name."""
    return sorted((data_dir() / "scenarios").glob("*.toml"))


def scenario_file(spec: str | Path) -> Path:
    """A scenario file's path, or a shipped scenario's by its stem (``cut_in_mid_close``)."""
    path = Path(spec)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    shipped = {p.stem: p for p in shipped_scenarios()}
    if str(spec) in shipped:
        return shipped[str(spec)]
    raise ConfigError(
        f"unknown scenario '{spec}': no such file, and no shipped scenario of that name "
        f"(they are {', '.join(shipped)})"
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and check one scenario file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read scenario file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return scenario_from_mapping(raw, str(path), default_name=path.stem, base_dir=path.parent)


def scenario_from_mapping(
    raw: Mapping[str, Any],
    source: str = "<scenario>",
    default_name: str = "scenario",
    base_dir: Path | None = None,
) -> Scenario:
    """A scenario from parsed TOML (``source`` names it in the error lines)."""
    _known(source, "", raw, _TOP_KEYS)
    get = _Reader(source, raw)
    trace = _trace(source, raw, base_dir)
    events = tuple(
        _event(source, i, item, trace.duration_s)
        for i, item in enumerate(_table_list(source, raw.get("event", [])))
    )
    return Scenario(
        name=get.text("name", default_name),
        source=source,
        trace=trace,
        description=get.text("description", ""),
        initial_gap_m=get.number("initial_gap_m", None, _positive),
        initial_speed_mps=get.number("initial_speed_mps", None, _non_negative),
        events=tuple(sorted(events, key=lambda e: e.time_s)),
        noise=_noise(source, raw.get("noise")),
        measurement_delay_s=get.number("measurement_delay_s", 0.0, _non_negative),
        actuator_delay_s=get.number("actuator_delay_s", 0.0, _non_negative),
    )


def _trace(source: str, raw: Mapping[str, Any], base_dir: Path | None) -> DriveCycle:
    if ("cycle" in raw) == ("trace" in raw):
        raise ConfigError(f"{source}: give exactly one of 'cycle' and '[trace]'")
    if "cycle" in raw:
        spec = _Reader(source, raw).text("cycle", "")
        path = Path(spec)
        if base_dir is not None and not path.is_absolute() and (base_dir / path).is_file():
            spec = str(base_dir / path)
        try:
            return load_cycle(spec)
        except EcoAccError as exc:
            raise ConfigError(f"{source}: 'cycle': {exc}") from None
    table = raw["trace"]
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: 'trace' must be a table (speed_mps, duration_s)")
    _known(source, "trace.", table, ("speed_mps", "duration_s"))
    get = _Reader(source, table, "trace.")
    speed = get.number("speed_mps", _REQUIRED, _non_negative)
    duration = get.number("duration_s", _REQUIRED, _positive)
    t = np.append(np.arange(0.0, duration, TRACE_SAMPLE_S), duration)
    return DriveCycle(f"constant-{speed:g}mps", t, np.full_like(t, speed), f"constant:{speed:g}")


def _event(source: str, index: int, item: Mapping[str, Any], duration_s: float) -> Event:
    prefix = f"event[{index}]."
    kind = item.get("kind")
    if kind not in EVENT_KINDS:
        raise ConfigError(
            f"{source}: '{prefix}kind' must be one of {', '.join(EVENT_KINDS)}, got {kind!r}"
        )
    _known(source, prefix, item, _EVENT_KEYS[kind])
    get = _Reader(source, item, prefix)
    time_s = get.number("time_s", _REQUIRED, _non_negative)
    if time_s > duration_s:
        raise ConfigError(
            f"{source}: '{prefix}time_s' lies after the trace's end ({duration_s:g} s), "
            f"got {time_s:g}"
        )
    if kind == "brake":
        return Event(
            kind,
            time_s,
            decel_mps2=get.number("decel_mps2", _REQUIRED, _positive),
            to_speed_mps=get.number("to_speed_mps", 0.0, _non_negative),
        )
    if kind == "dropout":
        return Event(kind, time_s, duration_s=get.number("duration_s", _REQUIRED, _positive))
    then = get.text("then", "constant")
    if then not in THEN_MODES:
        raise ConfigError(f"{source}: '{prefix}then' must be one of {THEN_MODES}, got {then!r}")
    if kind == "cut_out":
        gap = get.number("gap_m", None, _positive)
        speed = get.number("speed_mps", None, _non_negative)
        if (gap is None) != (speed is None):
            raise ConfigError(
                f"{source}: '{prefix}gap_m' and '{prefix}speed_mps' go together "
                "(both: the next car; neither: no target)"
            )
        return Event(kind, time_s, gap_m=gap, speed_mps=speed, then=then)
    gap = get.number("gap_m", None, _positive)
    ttc = get.number("ttc_s", None, _positive)
    if (gap is None) == (ttc is None):
        raise ConfigError(f"{source}: '{prefix}' needs exactly one of 'gap_m' and 'ttc_s'")
    speed = get.number("speed_mps", _REQUIRED, _non_negative)
    return Event(kind, time_s, gap_m=gap, ttc_s=ttc, speed_mps=speed, then=then)


def _noise(source: str, table: Any) -> Noise:
    if table is None:
        return Noise()
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}: 'noise' must be a table")
    _known(source, "noise.", table, (*Noise.__dataclass_fields__,))
    get = _Reader(source, table, "noise.")
    seed = table.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{source}: 'noise.seed' must be an integer >= 0, got {seed!r}")
    return Noise(
        gap_std_m=get.number("gap_std_m", RADAR_GAP_STD_M, _non_negative),
        front_speed_std_mps=get.number(
            "front_speed_std_mps", RADAR_FRONT_SPEED_STD_MPS, _non_negative
        ),
        gap_bias_m=get.number("gap_bias_m", 0.0, None),
        front_speed_bias_mps=get.number("front_speed_bias_mps", 0.0, None),
        seed=seed,
    )


# --- checks ----------------------------------------------------------------------

_REQUIRED = object()
Check = Callable[[float], str | None]


def _positive(value: float) -> str | None:
    return None if value > 0.0 else "must be > 0"


def _non_negative(value: float) -> str | None:
    return None if value >= 0.0 else "must be >= 0"


def _known(source: str, prefix: str, table: Mapping[str, Any], keys: tuple[str, ...]) -> None:
    for key in table:
        if key not in keys:
            raise ConfigError(f"{source}: unknown key '{prefix}{key}' (known: {', '.join(keys)})")


def _table_list(source: str, value: Any) -> list[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        raise ConfigError(f"{source}: 'event' must be an array of tables ([[event]])")
    return value


class _Reader:
    """Typed reads of one table's keys, each failure one line naming the file and key."""

    def __init__(self, source: str, table: Mapping[str, Any], prefix: str = "") -> None:
        self.source, self.table, self.prefix = source, table, prefix

    def _missing(self, key: str) -> ConfigError:
        return ConfigError(f"{self.source}: '{self.prefix}{key}' is required")

    def text(self, key: str, default: Any) -> Any:
        if key not in self.table:
            if default is _REQUIRED:
                raise self._missing(key)
            return default
        value = self.table[key]
        if not isinstance(value, str):
            raise ConfigError(
                f"{self.source}: '{self.prefix}{key}' must be a string, got {type(value).__name__}"
            )
        return value

    def number(self, key: str, default: Any, check: Check | None) -> Any:
        if key not in self.table:
            if default is _REQUIRED:
                raise self._missing(key)
            return default
        value = self.table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(
                f"{self.source}: '{self.prefix}{key}' must be a number, got {type(value).__name__}"
            )
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{self.source}: '{self.prefix}{key}' must be finite, got {value}")
        problem = check(value) if check else None
        if problem:
            raise ConfigError(f"{self.source}: '{self.prefix}{key}' {problem}, got {value:g}")
        return value
