"""The vehicle study: do the controllers keep their benefit on other cars?

Each vehicle is the default config with a few keys changed (mass, motor map, gear
ratio); for each, the DP table is found or solved and ``front``, ``idm``, ``dp1``,
``dp2`` and the ``oracle`` drive the cycles under both protocols. The study checks the
acceptance rule for the deployable DP controllers on every vehicle and cycle (trip
protocol): above the front vehicle and IDM, an oracle share of at least
:data:`MIN_ORACLE_SHARE`, no collision, no step beyond the gap limit.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import Config, config_to_toml, load_config
from ..fileio import write_json_atomic, write_text_atomic
from ..model import build_models
from ..policies import evaluate
from ..provenance import digest, toolkit_hash
from .common import CONTROLLERS, STUDY_POLICIES, as_mapping, read_cached, study_rows, with_overrides
from .figures import vehicle_study_figure

_log = logging.getLogger(__name__)

MIN_ORACLE_SHARE = 0.45
PROTOCOLS = ("trip", "paper")
MC_AC59 = {
    "efficiency_map": "builtin:mc_ac59_efficiency.csv",
    "torque_limits": "builtin:mc_ac59_limits.csv",
}


@dataclass(frozen=True)
class Vehicle:
    """A named car: the config keys that differ from the defaults (a TOML mapping)."""

    name: str
    overrides: Mapping[str, Mapping[str, Any]]

    def config(self, base: Config) -> Config:
        """``base`` with the overrides applied (``base`` keeps everything else)."""
        return with_overrides(base, self.overrides, f"vehicle {self.name}")


#: The study's cars: the paper's MC_AC75 car at six masses and the MC_AC59 car.
MC_AC75_MASSES_KG = (1200, 1400, 1600, 1850, 2100, 2400)
DEFAULT_VEHICLES = (
    *(Vehicle(f"mc_ac75_{m}kg", {"vehicle": {"mass_kg": float(m)}}) for m in MC_AC75_MASSES_KG),
    Vehicle(
        "mc_ac59_1300kg",
        {"vehicle": {"mass_kg": 1300.0, "gear_ratio": 6.8}, "motor": dict(MC_AC59)},
    ),
)


def vehicle_from_file(path: str) -> Vehicle:
    """A vehicle file (any subset of the config keys, ``builtin:NAME`` too) as a Vehicle."""
    config = load_config(path)
    default = as_mapping(Config())
    own = as_mapping(config)
    overrides = {
        section: {k: v for k, v in values.items() if default[section].get(k) != v}
        for section, values in own.items()
    }
    name = Path(path.removeprefix("builtin:")).stem
    return Vehicle(name, {s: v for s, v in overrides.items() if v})


@dataclass
class VehicleResult:
    """One vehicle's figures: the car's key numbers and one row per run."""

    vehicle: str
    mass_kg: float
    motor: str
    peak_accel_mps2: float  # peak motor force over mass: the acceleration reserve
    rows: list[dict[str, Any]] = field(default_factory=list)

    def row(self, policy: str, cycle: str, protocol: str) -> dict[str, Any]:
        return next(
            r
            for r in self.rows
            if r["policy"] == policy and r["cycle"] == cycle and r["protocol"] == protocol
        )


def run_vehicle(
    vehicle: Vehicle,
    base: Config,
    cycles: Sequence[str],
    artifacts_dir: Path,
    progress: bool = True,
) -> VehicleResult:
    """Solve (or find) the vehicle's DP table and drive every study policy."""
    config = vehicle.config(base)
    models = build_models(config)
    result = evaluate(
        list(STUDY_POLICIES),
        list(cycles),
        list(PROTOCOLS),
        config,
        models,
        progress=progress,
        artifacts_dir=artifacts_dir,
    )
    return VehicleResult(
        vehicle=vehicle.name,
        mass_kg=config.vehicle.mass_kg,
        motor=Path(config.motor.efficiency_map.removeprefix("builtin:")).stem,
        peak_accel_mps2=models.controller.fit.force_bar_N / config.vehicle.mass_kg,
        rows=study_rows(result.rows),
    )


def study_key(vehicle: Vehicle, base: Config, cycles: Sequence[str]) -> str:
    """What a vehicle's result depends on: its config, the cycles, the toolkit."""
    return digest(config_to_toml(vehicle.config(base)), list(cycles), toolkit_hash())


def run_study(
    vehicles: Sequence[Vehicle],
    base: Config,
    cycles: Sequence[str],
    out_dir: Path,
    artifacts_dir: Path,
    progress: bool = True,
    on_vehicle: Callable[[VehicleResult], None] | None = None,
) -> list[VehicleResult]:
    """Every vehicle in turn; a vehicle whose inputs did not change is read back."""
    results = []
    for vehicle in vehicles:
        path = out_dir / f"vehicle-{vehicle.name}.json"
        key = study_key(vehicle, base, cycles)
        cached = _read_cached(path, key)
        if cached is None:
            _log.info("vehicle study: %s", vehicle.name)
            result = run_vehicle(vehicle, base, cycles, artifacts_dir, progress)
            write_json_atomic(path, {"key": key, **result.__dict__})
        else:
            result = cached
        results.append(result)
        if on_vehicle is not None:
            on_vehicle(result)
    return results


def _read_cached(path: Path, key: str) -> VehicleResult | None:
    data = read_cached(path, key)
    return None if data is None else VehicleResult(**data)


@dataclass(frozen=True)
class Finding:
    """One breach of the acceptance rule."""

    vehicle: str
    policy: str
    cycle: str
    problem: str


def check_acceptance(results: Sequence[VehicleResult]) -> list[Finding]:
    """Every (vehicle, controller, cycle) that misses the rule (trip protocol)."""
    findings = []
    for result in results:
        for cycle in sorted({r["cycle"] for r in result.rows}):
            front = result.row("front", cycle, "trip")["km_per_kWh"]
            idm = result.row("idm", cycle, "trip")["km_per_kWh"]
            for policy in CONTROLLERS:
                row = result.row(policy, cycle, "trip")
                for problem in _problems(row, front, idm):
                    findings.append(Finding(result.vehicle, policy, cycle, problem))
    return findings


def _problems(row: dict[str, Any], front: float, idm: float) -> list[str]:
    out = []
    if not row["km_per_kWh"] or row["km_per_kWh"] <= front:
        out.append("not above the front vehicle")
    if not row["km_per_kWh"] or row["km_per_kWh"] <= idm:
        out.append("not above IDM")
    share = row["oracle_gain_share"]
    if share is None or share < MIN_ORACLE_SHARE:
        out.append(f"oracle share {share if share is None else round(share, 3)}")
    if row["collisions"]:
        out.append(f"{row['collisions']} collision steps")
    if row["gap_violations"]:
        out.append(f"{row['gap_violations']} steps beyond the gap limit")
    if row.get("margin_violations"):
        out.append(f"{row['margin_violations']} steps inside the smallest gap")
    if row.get("trip_completed") is False:
        out.append("trip not completed")
    return out


def markdown_table(results: Sequence[VehicleResult], protocol: str = "trip") -> str:
    """Ratio % (oracle share) per vehicle, policy and cycle, and the largest gap used."""
    cycles = sorted({r["cycle"] for r in results[0].rows}) if results else []
    head = ["vehicle", "peak accel. [m/s²]", "policy", *cycles, "largest gap [m]"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(["---"] * len(head)) + " |"]
    for result in results:
        for policy in ("idm", *CONTROLLERS, "oracle"):
            cells = []
            for cycle in cycles:
                row = result.row(policy, cycle, protocol)
                share = row["oracle_gain_share"]
                cells.append(
                    f"{row['ratio_vs_front_pct']:.1f}" + (f" ({share:.2f})" if share else "")
                )
            gap = max(result.row(policy, c, protocol)["max_gap_m"] for c in cycles)
            lines.append(
                f"| {result.vehicle} | {result.peak_accel_mps2:.2f} | {policy} | "
                + " | ".join(cells)
                + f" | {gap:.0f} |"
            )
    return "\n".join(lines)


def write_study(results: Sequence[VehicleResult], out_dir: Path) -> dict[str, Path]:
    """``vehicles.md`` (both protocols, the findings), ``vehicles.json`` and the figure."""
    findings = check_acceptance(results)
    verdict = (
        "Every vehicle meets the rule."
        if not findings
        else "\n".join(f"- {f.vehicle}, {f.policy}, {f.cycle}: {f.problem}" for f in findings)
    )
    text = "\n\n".join(
        [
            "# Vehicle study: ratio to the front vehicle [%] (oracle share)",
            f"Rule (trip protocol, DP-I and DP-II): above the front vehicle and IDM, oracle "
            f"share >= {MIN_ORACLE_SHARE}, no collision, no step beyond the gap limit.",
            verdict,
            "## Trip protocol",
            markdown_table(results, "trip"),
            "## Paper protocol",
            markdown_table(results, "paper"),
            "![ratio and oracle share against the vehicle](vehicles.png)",
        ]
    )
    paths = {
        "markdown": write_text_atomic(out_dir / "vehicles.md", text + "\n"),
        "json": write_json_atomic(
            out_dir / "vehicles.json",
            {
                "vehicles": [r.__dict__ for r in results],
                "findings": [f.__dict__ for f in findings],
            },
        ),
        "figure": vehicle_study_figure(
            results, CONTROLLERS, MIN_ORACLE_SHARE, out_dir / "vehicles.png"
        ),
    }
    return paths
