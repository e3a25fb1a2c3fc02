"""DP-Backward (paper section V-A-1): the value table V(d, v, v_f) as an artefact.

The table is solved by discounted value iteration (:func:`.engine.value_iteration`)
with the front-speed Markov chain fitted to the training cycles, and stored as
``<name>.npz`` (arrays) plus ``<name>.json`` (grids, units, model coefficients,
transition model, training cycles, convergence, hashes). ``inputs_hash``
identifies what the table was computed from (config, model, chain), so a
table is reused instead of recomputed; ``content_hash`` guards the arrays.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..config import Config, DpConfig, hashed_fields
from ..cycles import load_cycle, select_training_cycles
from ..errors import EcoAccError
from ..fileio import write_atomic, write_json_atomic
from ..model import Models
from .accelerate import REVISION as ACCELERATED_REVISION
from .engine import CarFollowingGrid, StationarySolution, value_iteration
from .grid import UniformAxis, interp_trilinear
from .markov import FrontSpeedChain, fit_front_speed_chain
from .moves import INFEASIBLE_COST_J, grid_moves

FORMAT_VERSION = 2


@dataclass
class ValueTable:
    """A solved DP-Backward table and what it was computed from."""

    gap: UniformAxis
    speed: UniformAxis
    front_speed: UniformAxis
    value_J: np.ndarray  # (nd, nv, nvf)
    policy_accel_mps2: np.ndarray  # (nd, nv, nvf) optimal (v+ - v) / dt, float32; 0 if infeasible
    feasible: np.ndarray  # (nd, nv, nvf)
    chain: FrontSpeedChain
    discount: float
    metadata: dict[str, Any]

    @property
    def axes(self) -> tuple[UniformAxis, UniformAxis, UniformAxis]:
        return self.gap, self.speed, self.front_speed

    @property
    def content_hash(self) -> str:
        return _content_hash(self.value_J, self.policy_accel_mps2, self.chain.matrix)


def table_grids(config: Config) -> tuple[UniformAxis, UniformAxis]:
    """(gap axis, speed axis) of the DP table; the front speed shares the speed axis."""
    gap = UniformAxis.spanning(0.0, config.constraints.gap_max_m, config.dp.gap_step_m)
    speed = UniformAxis.spanning(0.0, config.constraints.speed_max_mps, config.dp.speed_step_mps)
    return gap, speed


def training_cycles(config: Config, evaluated: str | None = None) -> tuple[str, ...]:
    """The training set: ``dp.train_cycles``, minus the evaluated cycle in leave-one-out mode."""
    return select_training_cycles(config.dp.train_cycles, config.dp.training, evaluated)


def training_chain(config: Config, train_cycles: Sequence[str]) -> FrontSpeedChain:
    """The front-speed chain of the training cycles on the table's speed axis."""
    _, speed = table_grids(config)
    cycles = [load_cycle(c) for c in train_cycles]
    return fit_front_speed_chain(cycles, speed, config.simulation.time_step_s)


def table_grid(config: Config, models: Models) -> CarFollowingGrid:
    """The DP's state grid, moves and constraints for ``config``."""
    gap, speed = table_grids(config)
    dt = config.simulation.time_step_s
    dp = config.dp
    moves = grid_moves(models, speed, dt, config.constraints, dp.full_throttle_moves, dp.energy)
    return CarFollowingGrid(gap, speed, moves, config.constraints, dt, config.dp.gap_weight_W_per_m)


def solve_stationary(
    grid: CarFollowingGrid,
    chain: FrontSpeedChain,
    dp: DpConfig,
    progress: bool = True,
    initial_value_J: np.ndarray | None = None,
) -> StationarySolution:
    """The stationary DP on ``grid`` with the ``[dp]`` solver settings."""
    return value_iteration(
        grid,
        chain,
        dp.discount,
        dp.tolerance_J,
        dp.max_iterations,
        dp.evaluation_sweeps,
        progress=progress,
        initial_value_J=initial_value_J,
        solver=dp.solver,
    )


def solve_value_table(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    progress: bool = True,
    chain: FrontSpeedChain | None = None,
    start: ValueTable | None = None,
) -> ValueTable:
    """Fit the chain (unless given) and solve the stationary DP, from ``start``'s values
    interpolated onto this grid (a coarser table of the same problem) or from zero."""
    grid = table_grid(config, models)
    gap, speed, moves, dt = grid.gap, grid.speed, grid.moves, grid.dt_s
    chain = chain or training_chain(config, train_cycles)
    dp = config.dp
    initial = None if start is None else _interpolated(start, gap, speed)
    solution = solve_stationary(grid, chain, dp, progress, initial)
    rows = np.arange(speed.n)[None, :, None]
    accel = (moves.next_speed_mps[rows, solution.policy] - speed.points[None, :, None]) / dt
    accel = np.where(solution.feasible, accel, 0.0).astype(np.float32)
    metadata = _metadata(config, models, chain, solution, inputs_hash(config, models, chain))
    metadata["initial_values"] = (
        "zero" if start is None else f"interpolated from table {start.content_hash[:12]}"
    )
    table = ValueTable(
        gap,
        speed,
        speed,
        solution.value_J,
        accel,
        solution.feasible,
        chain,
        dp.discount,
        metadata,
    )
    table.metadata["content_hash"] = table.content_hash
    return table


#: [dp] keys of the look-ahead controllers and the chain's training set: not the table's
FORWARD_ONLY_KEYS = (
    "train_cycles",
    "training",
    "forward_speed_step_mps",
    "forward_refine_step_mps",
    "forward2_speed_step_mps",
    "forward2_refine_step_mps",
    "front_predictor",
    "front_chain",
)


#: [constraints] keys of the command layer (braking jerk, safety check), not the table's
COMMAND_ONLY_KEYS = (
    "jerk_max_mps3",
    "jerk_max_low_speed_mps3",
    "high_speed_mps",
    "safety_front_decel_mps2",
    "safety_host_decel_mps2",
    "safety_reaction_s",
    "safety_measurement_delay_s",
    "safety_actuator_delay_s",
    "safety_gap_error_m",
)


def inputs_hash(config: Config, models: Models, chain: FrontSpeedChain) -> str:
    """Hash of everything the table depends on (reuse key)."""
    keys = {
        "format": FORMAT_VERSION,
        "dp": {
            k: v for k, v in hashed_fields("dp", config.dp).items() if k not in FORWARD_ONLY_KEYS
        },
        "constraints": {
            k: v
            for k, v in hashed_fields("constraints", config.constraints).items()
            if k not in COMMAND_ONLY_KEYS
        },
        "vehicle": asdict(config.vehicle),
        "time_step_s": config.simulation.time_step_s,
        "controller_model": asdict(models.controller.fit),
    }
    if config.dp.solver == "accelerated":
        keys["accelerated_revision"] = ACCELERATED_REVISION
    digest = hashlib.sha256(json.dumps(keys, sort_keys=True).encode())
    digest.update(np.ascontiguousarray(chain.matrix).tobytes())
    return digest.hexdigest()


def _interpolated(table: ValueTable, gap: UniformAxis, speed: UniformAxis) -> np.ndarray:
    """``table``'s values at the nodes of a (finer) grid, front speed on the speed axis."""
    g, v, f = np.meshgrid(gap.points, speed.points, speed.points, indexing="ij")
    return interp_trilinear(table.value_J, table.axes, g, v, f)


def _content_hash(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def _metadata(
    config: Config, models: Models, chain: FrontSpeedChain, solution: StationarySolution, key: str
) -> dict[str, Any]:
    gap, speed = table_grids(config)
    return {
        "kind": "ecoacc.dp_value_table",
        "format": FORMAT_VERSION,
        "toolkit_version": __version__,
        "axes": {
            "gap_m": gap.to_dict(),
            "speed_mps": speed.to_dict(),
            "front_speed_mps": speed.to_dict(),
        },
        "value_units": "J (controller-model battery energy, discounted cost-to-go)",
        "policy_units": "m/s^2 (optimal next host speed minus the speed, over the time step)",
        "formulation": "discounted value iteration (modified policy iteration)",
        "solver": solution.solver,
        "discount": config.dp.discount,
        "infeasible_cost_J": INFEASIBLE_COST_J,
        "time_step_s": config.simulation.time_step_s,
        "gap_weight_W_per_m": config.dp.gap_weight_W_per_m,
        "constraints": asdict(config.constraints),
        "controller_model": asdict(models.controller.fit),
        "transition_model": {
            "kind": "Markov chain P(v_f+ | v_f) on the speed axis",
            "train_cycles": list(chain.cycles),
        },
        "convergence": {
            "iterations": solution.iterations,
            "sweeps": solution.sweeps,
            "residual_J": solution.residual_J,
            "tolerance_J": config.dp.tolerance_J,
            "converged": solution.converged,
            "seconds": solution.seconds,
            "state_action_evaluations": solution.state_action_evaluations,
            "exact_front_speeds_mps": [float(speed.points[f]) for f in solution.exact_front_speeds],
            "front_speed_corrections": solution.front_speed_corrections,
            "creep_sweeps": solution.creep_sweeps,
            "evaluations_per_second": solution.state_action_evaluations
            / max(solution.seconds, 1e-9),
        },
        "feasible_states": int(solution.feasible.sum()),
        "states": int(solution.feasible.size),
        "inputs_hash": key,
    }


def table_stem(train_cycles: Sequence[str], key: str) -> str:
    return f"value_table-{'+'.join(train_cycles)}-{key[:12]}"


def value_table_path(table: ValueTable, folder: str | Path) -> Path:
    """Where ``save_value_table`` keeps this table: ``<folder>/<stem>.npz``."""
    return Path(folder) / f"{table_stem(table.chain.cycles, table.metadata['inputs_hash'])}.npz"


def save_value_table(table: ValueTable, folder: str | Path) -> Path:
    """Write ``<stem>.npz`` and ``<stem>.json`` atomically; returns the npz path."""
    arrays = {
        "value_J": table.value_J,
        "policy_accel_mps2": table.policy_accel_mps2,
        "feasible": table.feasible,
        "chain_matrix": table.chain.matrix,
        "chain_counts": table.chain.counts,
    }
    return write_table_files(value_table_path(table, folder), arrays, table.metadata)


def write_table_files(npz: Path, arrays: dict[str, np.ndarray], metadata: dict) -> Path:
    """``npz`` (the arrays, compressed) and its ``.json`` (the metadata), each atomically;
    returns ``npz``."""

    def write_npz(tmp: Path) -> None:
        with tmp.open("wb") as handle:
            np.savez_compressed(handle, **arrays)

    write_atomic(npz, write_npz)
    write_json_atomic(npz.with_suffix(".json"), metadata)
    return npz


def read_table_files(npz_path: Path, what: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(metadata, arrays) of files written by :func:`write_table_files`; ``what`` names the
    table in the error."""
    try:
        metadata = json.loads(npz_path.with_suffix(".json").read_text(encoding="utf-8"))
        with np.load(npz_path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, KeyError) as exc:
        raise EcoAccError(f"{npz_path}: cannot read {what}: {exc}") from None
    return metadata, arrays


def load_value_table(npz_path: str | Path) -> ValueTable:
    """Read a table written by :func:`save_value_table`, checking its content hash."""
    npz_path = Path(npz_path)
    metadata, arrays = read_table_files(npz_path, "value table")
    axes = metadata["axes"]
    gap, speed, front = (UniformAxis(**axes[k]) for k in ("gap_m", "speed_mps", "front_speed_mps"))
    chain = FrontSpeedChain(
        front,
        arrays["chain_matrix"],
        arrays["chain_counts"],
        tuple(metadata["transition_model"]["train_cycles"]),
    )
    discount = float(metadata["discount"])
    table = ValueTable(
        gap,
        speed,
        front,
        arrays["value_J"],
        arrays["policy_accel_mps2"],
        arrays["feasible"],
        chain,
        discount,
        metadata,
    )
    if table.content_hash != metadata.get("content_hash"):
        raise EcoAccError(f"{npz_path}: content hash mismatch (corrupted or edited table)")
    return table


def find_value_table(
    config: Config, models: Models, chain: FrontSpeedChain, folder: str | Path
) -> ValueTable | None:
    """The table for these inputs if ``folder`` holds it (nothing is solved)."""
    path = Path(folder) / f"{table_stem(chain.cycles, inputs_hash(config, models, chain))}.npz"
    return load_value_table(path) if path.is_file() else None


def ensure_value_table(
    config: Config,
    models: Models,
    train_cycles: Sequence[str],
    folder: str | Path,
    progress: bool = True,
    start: ValueTable | None = None,
) -> ValueTable:
    """The table for these inputs: loaded from ``folder`` if there, else solved (from
    ``start``, see :func:`solve_value_table`) and saved."""
    chain = training_chain(config, train_cycles)
    table = find_value_table(config, models, chain, folder)
    if table is not None:
        return table
    table = solve_value_table(
        config, models, train_cycles, progress=progress, chain=chain, start=start
    )
    save_value_table(table, folder)
    return table
