"""``ecoacc-export``: every policy's C sources, a Makefile, a harness and ``manifest.json``.

The output folder is written as a whole: everything is rendered into a fresh
temporary folder beside it, which then replaces the old one, so a failed
export leaves the previous output as it was. Identical inputs give
byte-identical files (no timestamps, no absolute paths, sorted JSON). The
manifest records the configuration; a folder that holds another
configuration's export (or files that are no export) is replaced only with
``force`` (:mod:`.folder`). What the manifest measures (the table coding's closed loop,
the footprint) comes from the checking layer above, :data:`ExportChecks`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import __version__
from ..config import Config
from ..dp.expected import expected_value_table
from ..dp.table import ValueTable, ensure_value_table, training_cycles
from ..errors import EcoAccError
from ..model import Models, build_models
from ..policies import ExportTable, PolicyKind, PolicySpec, exported_names, exported_specs
from ..resources import dbc_path
from .components import (
    Component,
    Role,
    adp_policy_component,
    core_component,
    dp_policy_component,
    hil_component,
    network_component,
    rl_policy_component,
    runtime_component,
    table_component,
)
from .folder import check_export_folder, config_record
from .lut import TableExport, build_table_export, check_grid_request, table_errors
from .onnx_c import load_network
from .plan import check_output_name, render_planned
from .prefix import DEFAULT_PREFIX, check_prefix, default_path
from .render import banner, environment, symbol

_log = logging.getLogger(__name__)

POLICIES = exported_names()
#: DP-I's own table (its expected cost-to-go), exported on the value table's grid and storage
EXPECTED_TABLE = "dp1_expected"
EXPECTED_DESCRIPTION = (
    "DP-I's expected cost-to-go E(g, v+, v_f) = sum_l P(v_f,l | v_f) V(g + v_f,l dt/2, v+, "
    "v_f,l), g = gap + v_f dt/2 - host travel, J"
)
DEFAULT_TABLE_DTYPE = "uint16"
#: The default table grid: chosen per export by the closed loop (:mod:`..verify.coding`).
AUTO_GRID = "auto"


@dataclass(frozen=True)
class ExportRequest:
    """What to export, and how."""

    policies: tuple[str, ...] = POLICIES
    table_dtype: str = DEFAULT_TABLE_DTYPE
    #: (gap step m, speed step m/s[, front step m/s]); None: as solved; AUTO_GRID: the
    #: smallest candidate coding that keeps the closed loop within tolerance (verify.coding)
    table_grid: tuple[float, ...] | str | None = AUTO_GRID
    closed_loop: bool = True  # measure the table's closed-loop cost (DP-I, three cycles)
    explicit: bool = False  # policies were named: a missing artefact is an error, not a skip
    #: the HiL CAN layout: CAN pack/unpack, E2E and the ECU program (None: not exported)
    dbc: Path | None = field(default_factory=dbc_path)
    #: the export's symbol prefix (every external symbol, macro, type and file name)
    prefix: str = DEFAULT_PREFIX
    #: replace a folder that holds another configuration's export (or no export)
    force: bool = False


@dataclass(frozen=True)
class ExportChecks:
    """The measurements an export records in its manifest. They run the generated code or
    the closed loop, so the checking layer above supplies them (``verify.checks.EXPORT_CHECKS``)."""

    #: the table coding for AUTO_GRID: (table, expected, models, config, storage, progress) ->
    #: a coding with ``grid``, ``value_export``, ``expected_export`` and ``report()``
    choose_coding: Callable[..., Any]
    #: (kind, table, export, models, config) -> per cycle, km/kWh on the float64 and on the
    #: exported table
    closed_loop_change: Callable[..., dict[str, dict[str, Any]]]
    #: a written export folder -> its footprint per target
    footprints: Callable[[Path], dict[str, Any]]


@dataclass
class ExportResult:
    out_dir: Path
    manifest: dict[str, Any]


def export_policies(
    config: Config,
    artifacts_dir: Path,
    out_dir: Path,
    request: ExportRequest,
    progress: Callable[[str], None] | None = None,
    *,
    checks: ExportChecks,
) -> ExportResult:
    """Render every requested component and replace ``out_dir`` with the result
    (``progress``: a line per step; default: this module's log at INFO; ``checks``: what
    measures the coding, closed loop and footprint)."""
    progress = progress or _log.info
    check_front_model(config, request.policies)
    replaced = check_export_folder(out_dir, config, request.force)
    if replaced is not None:
        _log.warning(f"replacing {replaced} in {out_dir}/ (--force)")
    models = build_models(config)
    env = environment(check_prefix(request.prefix))
    components: list[Component] = [core_component(env, models, config)]
    skipped: dict[str, str] = {}
    table_info: dict[str, Any] | None = None
    expected_info: dict[str, Any] | None = None
    networks = []
    table_specs = _requested(PolicyKind.TABLE_LOOKAHEAD, request)
    if table_specs:
        grid = resolve_grid(request.table_grid, config)  # checked before minutes of solving
        table = _table(config, models, artifacts_dir)
        expected = expected_value_table(table, config)
        coding = None
        if grid == AUTO_GRID and not request.closed_loop:
            _log.warning("no closed-loop measurement (--no-closed-loop): table exported as solved")
            grid = None
        if grid == AUTO_GRID:
            coding = checks.choose_coding(
                table, expected, models, config, request.table_dtype, progress
            )
            grid, export = coding.grid, coding.value_export
            expected_export = coding.expected_export
        else:
            export = build_table_export(table, request.table_dtype, grid)
            expected_export = build_table_export(expected, request.table_dtype, grid)
        progress(f"value table {table.content_hash[:12]}: {_describe(export)}")
        measured = table_specs if request.closed_loop else ()
        reading_value = _reading(measured, ExportTable.VALUE)
        table_info = _table_info(table, export, grid)
        table_info |= _closed_loops(checks, reading_value, table, export, models, config, progress)
        if coding is not None:
            table_info["coding"] = coding.report()
        components.append(table_component(env, export))
        if _reading(table_specs, ExportTable.EXPECTED):
            expected_info = _expected_table_report(table, expected, expected_export, grid, progress)
            reading_expected = _reading(measured, ExportTable.EXPECTED)
            expected_info |= _closed_loops(
                checks, reading_expected, table, expected_export, models, config, progress
            )
        #: each table a step function may read: (coded table, component, its description)
        coded = {
            ExportTable.VALUE: (export, "value_table", None),
            ExportTable.EXPECTED: (expected_export, EXPECTED_TABLE, EXPECTED_DESCRIPTION),
        }
        emitted = {ExportTable.VALUE}
        for spec in table_specs:
            read, name, description = coded[spec.export.table]
            if spec.export.table not in emitted:  # a table's component before its first reader
                emitted.add(spec.export.table)
                components.append(table_component(env, read, name, description))
            components.append(dp_policy_component(env, spec, table, read, models, config, name))
    for spec in _requested(PolicyKind.VALUE_NETWORK, request):
        found = _adp_network(env, spec, models, config, artifacts_dir, request.explicit)
        if isinstance(found, str):
            skipped[spec.name] = found
            continue
        from ..adp.onnx_model import OnnxValueFunction  # deferred: onnxruntime

        component, net, path = found
        components.append(component)
        value_fn = OnnxValueFunction(path)
        components.append(adp_policy_component(env, spec, net, value_fn, models, config))
        networks.append(net)
    for spec in _requested(PolicyKind.POLICY_NETWORK, request):
        algo = spec.name
        found = _rl_network(env, spec, config, artifacts_dir)
        if found is None:
            why = f"no trained {algo} model for the config (run 'ecoacc rl train --algo {algo}')"
            if request.explicit:
                raise EcoAccError(why)
            skipped[algo] = why
            continue
        net_component, net = found
        components.append(net_component)
        components.append(rl_policy_component(env, spec, net, config))
        networks.append(net)
    runtime = runtime_component(env, tables=bool(table_specs), networks=bool(networks))
    if runtime.files:
        components.insert(1, runtime)  # after the core: what the tables and networks call
    step_functions = [c.name for c in components if c.role == Role.STEP_FUNCTION]
    if request.dbc is not None and step_functions:
        components.append(hil_component(env, Path(request.dbc), step_functions))
    components.append(_build_component(env, components, step_functions, networks, table_info))
    components.append(_cmake_component(env, components, request.prefix))
    components.append(_readme_component(env, components, config))  # lists the final names
    _check_plan(components, request.prefix)
    manifest = _manifest(components, config, request, table_info, expected_info, skipped)
    _write_folder(out_dir, components, manifest, checks.footprints)
    return ExportResult(out_dir, manifest)


def _requested(kind: PolicyKind, request: ExportRequest) -> tuple[PolicySpec, ...]:
    """The requested policies of ``kind`` with a C step function, in the registry's order."""
    return tuple(spec for spec in exported_specs(kind) if spec.name in request.policies)


def _reading(specs: Sequence[PolicySpec], table: ExportTable) -> tuple[PolicySpec, ...]:
    """The table look-ahead ``specs`` whose step function reads ``table``."""
    return tuple(spec for spec in specs if spec.export.table == table)


def check_front_model(config: Config, policies: Sequence[str]) -> None:
    """Refuse to export a policy whose ``[dp] front_predictor``, ``front_chain`` or
    ``energy`` the C lacks."""
    chain = config.dp.front_chain
    table_policies = [s.name for s in exported_specs(PolicyKind.TABLE_LOOKAHEAD)]
    on_table = [p for p in policies if p in table_policies]
    if on_table and chain != "speed":
        raise EcoAccError(
            f"{', '.join(on_table)}: the exported C reads the table of the front-speed chain; "
            f"[dp] front_chain = '{chain}' is Python only (export with 'speed')"
        )
    energy = config.dp.energy
    if on_table and energy != "controller":
        raise EcoAccError(
            f"{', '.join(on_table)}: the exported C prices moves with the controller model; "
            f"[dp] energy = '{energy}' is Python only (export with 'controller')"
        )
    kind = config.dp.front_predictor
    predicting = [s.name for s in exported_specs(*PolicyKind) if s.export.predicts_front]
    asked = [p for p in policies if p in predicting]
    if asked and kind != "linear":
        raise EcoAccError(
            f"{', '.join(asked)}: the exported C extrapolates the front speed linearly; "
            f"[dp] front_predictor = '{kind}' is Python only (export with 'linear')"
        )


def _expected_table_report(table, expected, export, grid, progress) -> dict[str, Any]:
    """What the value table's report says of V, for DP-I's expected cost-to-go table."""
    progress(f"DP-I expected cost-to-go {expected.content_hash[:12]}: {_describe(export)}")
    return _table_info(expected, export, grid) | {"value_table_hash": table.content_hash}


def _table_info(values, export: TableExport, grid) -> dict[str, Any]:
    """Storage, grid, ROM and errors of ``export`` against the float64 ``values``."""
    return {
        "source_hash": values.content_hash,
        "storage": export.storage,
        "layout": export.layout,
        "grid": list(grid) if grid else None,
        "barrier_cells": list(export.barrier_cells) if export.layout == "split" else None,
        "axes": [a.to_dict() for a in export.axes],
        "rom_bytes": export.rom_bytes,
        **table_errors(export, values),
    }


def _describe(export: TableExport) -> str:
    points = " x ".join(str(a.n) for a in export.axes)
    return f"{export.storage} ({export.layout}), {points} points, {export.rom_bytes} bytes ROM"


def _closed_loop(checks, kind, table, export, models, config, progress) -> dict[str, Any]:
    change = checks.closed_loop_change(kind, table, export, models, config)
    for cycle, row in change.items():
        progress(
            f"  {kind} on {cycle}: {row['float64_km_per_kWh']:.4f} -> "
            f"{row['exported_km_per_kWh']:.4f} km/kWh ({row['change_pct']:+.3f} %)"
        )
    return change


def _table(config, models, artifacts_dir) -> ValueTable:
    return ensure_value_table(config, models, training_cycles(config), artifacts_dir / "dp")


def resolve_grid(grid, config: Config) -> tuple[float, ...] | str | None:
    """The grid to export the table on (None: as solved; AUTO_GRID: chosen by measurement)."""
    if grid == AUTO_GRID:
        return grid
    if grid is not None:
        check_grid_request(grid, (config.dp.gap_step_m, config.dp.speed_step_mps))
    return grid


def _closed_loops(checks, specs, table, export, models, config, progress) -> dict[str, Any]:
    """``closed_loop_<name>``: each of ``specs`` (table look-ahead) on its coded table
    ``export``, against the float64 one."""
    return {
        f"closed_loop_{spec.name}": _closed_loop(
            checks, spec.name, table, export, models, config, progress
        )
        for spec in specs
    }


def _adp_network(
    env, spec: PolicySpec, models: Models, config: Config, artifacts_dir: Path, explicit: bool
):
    """(component, network, path), or why there is none (an error if ADP was named)."""
    # deferred: torch, onnxruntime (adp)
    from ..adp.artifact import adp_table_key, find_adp_model

    key = adp_table_key(config, models, training_cycles(config))
    path = find_adp_model(key, config, artifacts_dir / "adp")
    if path is None:
        why = f"no ADP value network for table {key[:12]} (run 'ecoacc adp train')"
        if explicit:
            raise EcoAccError(why)
        return why
    net = load_network(path, f"{spec.name}_value")
    _check_table_key(path, net.metadata, key)
    return network_component(env, net, path, spec.export.network_description), net, path


def _check_table_key(path: Path, metadata: dict[str, str], table_key: str) -> None:
    recorded = metadata.get("table_inputs_hash")
    if recorded != table_key:
        raise EcoAccError(
            f"{path}: trained on table {str(recorded)[:12]}, but the config's table is "
            f"{table_key[:12]} (retrain with 'ecoacc adp train')"
        )


def _rl_network(env, spec: PolicySpec, config: Config, artifacts_dir: Path):
    # deferred: torch, SB3 (rl)
    from ..rl.artifact import find_rl_model

    algo = spec.name
    path = find_rl_model(algo, tuple(config.rl.train_cycles), config, artifacts_dir / "rl")
    if path is None:
        return None
    net = load_network(path, algo)
    if net.n_inputs != 4:
        raise EcoAccError(f"{path}: expected 4 observations, the model takes {net.n_inputs}")
    want_outputs = spec.export.network_outputs
    if net.n_outputs != want_outputs:
        raise EcoAccError(f"{path}: expected {want_outputs} outputs, got {net.n_outputs}")
    return network_component(env, net, path, spec.export.network_description), net


def _build_component(env, components, step_policies, networks, table_info) -> Component:
    sources = sorted(
        name
        for c in components
        for name in c.files
        if name.endswith(".c") and name != "harness.c" and "/" not in name
    )
    fuzz = {
        f"fuzz/fuzz_{p}.c": render_planned(
            env, "fuzz_step.c.j2", {"banner": banner(f"{symbol(env, p)}_step"), "policy": p}
        )
        for p in step_policies
    }
    for net in networks:
        fuzz[f"fuzz/fuzz_net_{net.name}.c"] = render_planned(
            env, "fuzz_net.c.j2", {"banner": banner(symbol(env, f"net_{net.name}")), "net": net}
        )
    has_ecu = any("ecu/ecu_main.c" in c.files for c in components)
    if has_ecu:  # the ECU's receive path (ecu/ecu_rx.c), on any bus input
        fuzz["fuzz/fuzz_ecu_rx.c"] = render_planned(
            env, "fuzz_ecu_rx.c.j2", {"banner": banner("ecu/ecu_rx.c")}
        )
    context = {
        "banner": banner("the export's component list"),
        "version": __version__,
        "sources": sources,
        "policies": step_policies,
        "networks": networks,
        "has_table": table_info is not None,
        "fuzz_targets": [Path(name).stem for name in fuzz],
        # cantools' generated pack/unpack is third-party generator output, outside `make check`
        "check_sources": [name for name in sources if name != f"{symbol(env, 'can')}.c"],
        "has_ecu": has_ecu,
    }
    files = {
        **fuzz,
        "cppcheck-suppressions.txt": render_planned(env, "cppcheck-suppressions.txt", {}),
        "harness.c": render_planned(env, "harness.c.j2", context),
        "Makefile": render_planned(env, "Makefile.j2", context),
    }
    return Component(
        "build",
        Role.BUILD,
        files,
        "templates",
        "",
    )


def _cmake_component(env, components: list[Component], prefix: str) -> Component:
    """``CMakeLists.txt``: the library target, its install step and package config."""
    library = [
        name
        for c in components
        for name in sorted(c.files)
        if "/" not in name and name.endswith((".c", ".h")) and name != "harness.c"
    ]
    context = {
        "banner": banner("the export's component list")[3:-3].strip(),
        "prefix": prefix,
        "macro": prefix.upper(),
        "version": __version__,
        "sources": [n for n in library if n.endswith(".c")],
        "headers": [n for n in library if n.endswith(".h")],
    }
    files = {"CMakeLists.txt": render_planned(env, "CMakeLists.txt.j2", context)}
    return Component("cmake", Role.BUILD, files, "templates", "")


def _readme_component(env, components, config: Config) -> Component:
    files = sorted(
        (name, {"component": c.name, "role": c.role}) for c in components for name in c.files
    )
    readme = render_planned(
        env,
        "README.md.j2",
        {"version": __version__, "files": files, "time_step_s": config.simulation.time_step_s},
    )
    return Component("readme", Role.DOCS, {"README.md": readme}, "templates", "")


def _manifest(components, config, request, table_info, expected_info, skipped) -> dict[str, Any]:
    files = {}
    for component in components:
        for name, rendered in sorted(component.files.items()):
            files[name] = {
                "component": component.name,
                "role": component.role,
                "template": rendered.template,
                "bytes": len(rendered.text.encode()),
                "sha256": hashlib.sha256(rendered.text.encode()).hexdigest(),
            }
    return {
        "toolkit_version": __version__,
        "config": config_record(config),
        "prefix": request.prefix,
        "policies_requested": list(request.policies),
        "table_dtype": request.table_dtype,
        "table_grid": table_info["grid"] if table_info else None,
        "components": {
            c.name: {"role": c.role, "source": c.source, "source_hash": c.source_hash, **c.details}
            for c in components
        },
        "value_table": table_info,
        "dp1_expected_table": expected_info,
        "skipped": skipped,
        "files": files,
    }


def _check_plan(components: list[Component], prefix: str) -> None:
    """Every templated file is named as the export plan says (for the default prefix)."""
    for component in components:
        for name, rendered in component.files.items():
            if rendered.template is not None:
                check_output_name(rendered.template, default_path(name, prefix))


def _json(data: dict[str, Any]) -> str:
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def _write_folder(
    out_dir: Path,
    components: list[Component],
    manifest: dict[str, Any],
    footprints: Callable[[Path], dict[str, Any]],
) -> None:
    """Write everything into a temporary sibling, measure its ``footprints`` into the
    manifest, then swap it in (old output kept on failure)."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    tmp.chmod(0o755)  # mkdtemp's 0700 would make the output private
    try:
        for component in components:
            for name, rendered in component.files.items():
                (tmp / name).parent.mkdir(parents=True, exist_ok=True)
                (tmp / name).write_text(rendered.text, encoding="utf-8")
        (tmp / "manifest.json").write_text(_json(manifest), encoding="utf-8")
        manifest["footprint"] = footprints(tmp)
        (tmp / "manifest.json").write_text(_json(manifest), encoding="utf-8")
        old = out_dir.with_name(f".{out_dir.name}.old")
        if old.exists():
            shutil.rmtree(old)
        if out_dir.exists():
            out_dir.rename(old)
        tmp.rename(out_dir)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
