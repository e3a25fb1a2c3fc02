"""Golden data for the exported C: seeded inputs per component and the Python references.

:func:`write_golden` (``ecoacc-export --golden DIR``) writes ``<component>.json`` files:
the inputs the tests feed to the compiled harness and the outputs the toolkit's Python
side gives for them (onnxruntime for the networks, the Python controllers behind the C
step's input/output checks for the policies). Regenerating them is a deliberate change:
commit it with a reason.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import load_cycle
from ..dp.expected import expected_value_table
from ..dp.policies import FORWARD_POLICIES
from ..dp.table import ValueTable, ensure_value_table, training_cycles
from ..export.lut import DEFAULT_BARRIER_CELLS, TableExport, build_table_export
from ..export.onnx_c import load_network
from ..fileio import write_json_atomic
from ..model import Models, build_models
from ..policies import ExportTable, PolicyKind, exported_specs
from ..resources import shipped_adp_models_dir, shipped_rl_models_dir
from ..simulation.policy import IdmPolicy
from ..simulation.simulator import simulate
from .reference import ReferenceStep, as_inputs, output_values

SEED = 20261212
DEFAULT_OUT = Path("tests") / "golden"
#: Inputs the step functions must survive: NaN, infinities, invalid flag, out of range.
BAD_INPUTS = [
    [float("nan"), 10.0, 10.0, 1],
    [50.0, float("nan"), 10.0, 1],
    [50.0, 10.0, float("inf"), 1],
    [float("-inf"), 10.0, 10.0, 1],
    [50.0, 10.0, 10.0, 0],
    [-5.0, 10.0, 10.0, 1],
    [2500.0, 10.0, 10.0, 1],
    [50.0, -3.0, 10.0, 1],
    [50.0, 55.0, 60.0, 1],
    [0.0, 0.0, 0.0, 1],
    [1e-3, 30.0, 0.0, 1],
    [2000.0, 0.0, 40.0, 1],
    [50.0, 1e308, 10.0, 1],
]


def table_vectors(export: TableExport, rng: np.random.Generator, n: int = 300) -> dict[str, Any]:
    lows = np.array([a.min for a in export.axes])
    highs = np.array([a.max for a in export.axes])
    inside = rng.uniform(lows, highs, size=(n, 3))
    edges = np.array([lows - 1.0, highs + 1.0, lows, highs, (lows + highs) / 2])
    points = np.vstack([inside, edges])
    values = export.lookup(*points.T)
    return {"inputs": points.tolist(), "outputs": np.asarray(values).tolist()}


def policy_inputs(models: Models, config: Config, rng: np.random.Generator) -> np.ndarray:
    """A closed-loop stretch (IDM behind the front car), random states, then bad inputs."""
    run = simulate(
        IdmPolicy(config.idm, models, config.simulation.time_step_s),
        load_cycle("us06"),
        models,
        config,
    )
    traj = run.trajectory
    k = slice(0, 120)
    loop = np.column_stack(
        [traj["gap_m"][k], traj["speed_mps"][k], traj["front_speed_mps"][k], np.ones(120)]
    )
    c = config.constraints
    random_states = np.column_stack(
        [
            rng.uniform(0.5, 300.0, 80),
            rng.uniform(0.0, c.speed_max_mps, 80),
            rng.uniform(0.0, c.speed_max_mps, 80),
            np.ones(80),
        ]
    )
    return np.vstack(
        [
            loop,
            random_states,
            far_side_states(config),
            closing_states(),
            np.array(BAD_INPUTS),
            loop[:10],
        ]
    )


def closing_states() -> np.ndarray:
    """States closing in at speed on a slower car, where the safety check caps what a
    controller asks (a regeneration beyond the motor's limit there brakes less than asked)."""
    return np.array(
        [
            [30.0, 29.4, 20.0, 1.0],
            [28.0, 29.4, 20.0, 1.0],
            [40.0, 25.0, 12.0, 1.0],
            [22.0, 20.0, 10.0, 1.0],
        ]
    )


def far_side_states(config: Config) -> np.ndarray:
    """States near the largest gap with the front car pulling away: where a fallback that
    treated "too far" like "too close" braked hard."""
    gap_max = config.constraints.gap_max_m
    return np.array(
        [
            [gap_max - 1.0, 20.0, 25.0, 1.0],
            [gap_max - 10.0, 25.0, 27.0, 1.0],
            [0.95 * gap_max, 25.0, 26.0, 1.0],
            [gap_max, 30.0, 35.0, 1.0],
        ]
    )


def policy_vectors(reference, rows: np.ndarray) -> dict[str, Any]:
    outputs = [reference.step(x) for x in as_inputs(rows)]
    return {
        "inputs": [[_json_float(v) for v in r] for r in rows.tolist()],
        "outputs": [output_values(o) for o in outputs],
    }


def network_vectors(onnx_path: Path, n_inputs: int, lows, highs, rng, n: int = 400):
    # deferred: onnxruntime, loaded only to write network golden data
    import onnxruntime as ort

    x = rng.uniform(lows, highs, size=(n, n_inputs)).astype(np.float32)
    x = np.vstack([x, np.array([lows, highs], dtype=np.float32)])
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    y = session.run(None, {name: x})[0]
    return {"inputs": x.astype(np.float64).tolist(), "outputs": y.astype(np.float64).tolist()}


def _json_float(v: float) -> float | str:
    """JSON has no NaN or infinity: write them as strings the C harness reads."""
    if np.isnan(v):
        return "nan"
    if np.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def write_golden(manifest_dir: Path, out_dir: Path, config: Config, artifacts: Path) -> list[Path]:
    """Golden files for what ``manifest_dir`` (an export) contains."""
    manifest = json.loads((manifest_dir / "manifest.json").read_text())
    models = build_models(config)
    rng = np.random.default_rng(SEED)
    written = []
    table_info = manifest.get("value_table")
    rows = policy_inputs(models, config, rng)
    if table_info:
        table = ensure_value_table(config, models, training_cycles(config), artifacts / "dp")
        export = recorded_table_export(table, manifest, table_info)
        written.append(_write(out_dir / "table.json", table_vectors(export, rng)))
        written += _table_policy_golden(manifest, config, models, table, export, rows, out_dir)
    for spec in exported_specs(PolicyKind.VALUE_NETWORK):
        if spec.name in manifest["components"]:
            written.append(_adp_golden(spec, manifest, config, models, artifacts, rows, out_dir))
    written += _network_golden(manifest, config, artifacts, rng, out_dir)
    written += _rl_policy_golden(manifest, config, models, artifacts, rows, out_dir)
    return written


def recorded_table_export(
    table: ValueTable, manifest: dict[str, Any], info: dict[str, Any]
) -> TableExport:
    """The table export ``info`` (a table's record in ``manifest``) describes: its storage
    and grid, and in the split layout its soft-barrier widths, as the exporter coded it."""
    grid = manifest.get("table_grid")
    cells = info.get("barrier_cells")
    barrier_cells = tuple(cells) if cells else DEFAULT_BARRIER_CELLS
    return build_table_export(table, info["storage"], tuple(grid) if grid else None, barrier_cells)


def _table_policy_golden(manifest, config, models, table, export, rows, out_dir) -> list[Path]:
    """The table look-ahead policies' vectors, each on the coded table it reads."""
    specs = [
        s for s in exported_specs(PolicyKind.TABLE_LOOKAHEAD) if s.name in manifest["components"]
    ]
    coded = {ExportTable.VALUE: export}
    if any(s.export.table == ExportTable.EXPECTED for s in specs):
        expected = expected_value_table(table, config)
        info = manifest["dp1_expected_table"]
        coded[ExportTable.EXPECTED] = recorded_table_export(expected, manifest, info)
    written = []
    for spec in specs:
        policy = coded[spec.export.table].attach(FORWARD_POLICIES[spec.name](table, models, config))
        ref = ReferenceStep(policy, models, config, spec.export.keeps_front_trend)
        written.append(_write(out_dir / f"{spec.name}.json", policy_vectors(ref, rows)))
    return written


def _adp_golden(spec, manifest, config, models, artifacts, rows, out_dir) -> Path:
    # deferred: the ADP modules pull torch and onnxruntime
    from ..adp.controller import AdpForwardPolicy
    from ..adp.onnx_model import OnnxValueFunction

    source = manifest["components"][f"net_{spec.name}_value"]["source"]
    value_fn = OnnxValueFunction(find_onnx(source, config, artifacts))
    policy = AdpForwardPolicy(value_fn, models, config)
    ref = ReferenceStep(policy, models, config, spec.export.keeps_front_trend)
    return _write(out_dir / f"{spec.name}.json", policy_vectors(ref, rows))


def _network_golden(manifest, config, artifacts, rng, out_dir) -> list[Path]:
    written = []
    for name, comp in sorted(manifest["components"].items()):
        if not name.startswith("net_"):
            continue
        path = find_onnx(comp["source"], config, artifacts)
        net = load_network(path, name[4:])
        ranges = json.loads(net.metadata["input_ranges"])
        lows = [r[0] for r in ranges.values()]
        highs = [r[1] for r in ranges.values()]
        data = network_vectors(path, net.n_inputs, lows, highs, rng)
        written.append(_write(out_dir / f"{name}.json", data))
    return written


def _rl_policy_golden(manifest, config, models, artifacts, rows, out_dir) -> list[Path]:
    # deferred: the RL modules pull torch and Stable-Baselines3
    from ..rl.onnx_export import OnnxForcePolicyModel
    from ..rl.policy import RlPolicy

    written = []
    for spec in exported_specs(PolicyKind.POLICY_NETWORK):
        algo = spec.name
        if algo not in manifest["components"]:
            continue
        source = manifest["components"][f"net_{algo}"]["source"]
        policy = RlPolicy(OnnxForcePolicyModel(find_onnx(source, config, artifacts)))
        ref = ReferenceStep(policy, models, config, spec.export.keeps_front_trend)
        written.append(_write(out_dir / f"{algo}.json", policy_vectors(ref, rows)))
    return written


def find_onnx(file_name: str, config: Config, artifacts: Path) -> Path:
    shipped = (shipped_adp_models_dir(), shipped_rl_models_dir())
    for folder in (*shipped, artifacts / "adp", artifacts / "rl"):
        if (folder / file_name).is_file():
            return folder / file_name
    raise FileNotFoundError(file_name)


def _write(path: Path, data: dict[str, Any]) -> Path:
    return write_json_atomic(path, data)
