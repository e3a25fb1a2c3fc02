"""The exported components, each rendered from its template into {file name: text}.

A component also says what it is (its role) and where it came from (the hash
of its source artefact) for the manifest.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import casadi as ca
import jinja2
import numpy as np
from cantools.database.can.c_source import generate

from .. import activations, step_api
from ..can import e2e
from ..can.layout import CanLayout
from ..config import Config, ConstraintsConfig
from ..dp.moves import (
    INFEASIBLE_COST_J,
    INFEASIBLE_THRESHOLD_J,
    measured_gap_max_m,
    regain_accel_mps2,
)
from ..dp.policies import FORWARD_POLICIES, DpForward1Policy, DpForward2Policy
from ..dp.table import ValueTable
from ..errors import EcoAccError
from ..model import Models
from ..model import expressions as ex
from ..policies import PolicySpec, StepExport
from ..simulation.comfort import (
    accel_limit_mps2,
    decel_limits_mps2,
    delay_steps,
    has_comfort_limits,
    has_command_layer,
    safety_standstill_gap_m,
)
from ..step_api import FALLBACK_DECEL_MPS2, PLAN_STEPS, STEP_STATUS_DOCS, Status
from .casadi_c import CFunction, emit
from .cformat import c_array_body, c_double, c_float, c_identifier
from .lut import TableExport
from .onnx_c import VECTOR_LANES, VECTORS_PER_BLOCK, CNetwork
from .plan import (
    AdpContext,
    DpForwardContext,
    RenderedFile,
    RlPolicyContext,
    StepHeaderContext,
    pick,
    render_planned,
)
from .prefix import DEFAULT_PREFIX, with_macro_prefix
from .render import banner, symbol, symbol_prefix


class Role(StrEnum):
    """What a component is (``manifest.json``'s ``role``)."""

    CORE = "step API types, controller model, input/output checks"
    RUNTIME = "the C runtime: table lookup, network layers"
    TABLE = "lookup table"
    STEP_FUNCTION = "controller step function"
    NETWORK = "neural network inference"
    HIL = "CAN frames, E2E and the Linux ECU program"
    BUILD = "build: Makefile, CMake package, host test harness, fuzz targets, cppcheck suppressions"
    DOCS = "documentation"


def export_prefix(manifest: dict[str, Any]) -> str:
    """The symbol prefix an export was made with (the default for exports before it)."""
    return str(manifest.get("prefix", DEFAULT_PREFIX))


def step_policies(manifest: dict[str, Any]) -> list[str]:
    """The policies an export has a step function for, in the manifest's order."""
    return [n for n, c in manifest["components"].items() if c["role"] == Role.STEP_FUNCTION]


@dataclass
class Component:
    """Rendered files of one exported part, with its manifest entry."""

    name: str
    role: Role
    files: dict[str, RenderedFile]  # output path -> text and template
    source: str
    source_hash: str
    details: dict[str, Any] = field(default_factory=dict)


def trend_state_field(prefix: str) -> str:
    """The state of the policies that extrapolate the front speed's trend."""
    return f"{prefix}_trend_t trend; /* the front speed at the last valid step */"


def comfort_state_field(prefix: str) -> str:
    """The state of the command layer (comfort limits and safety check)."""
    return f"{prefix}_comfort_t comfort; /* the command layer: speeds, commands sent, gap */"


def far_limit_context(
    config: Config, lookup_gap_top_m: float | None = None
) -> dict[str, str] | None:
    """The priced far limit's constants (``[constraints] gap_max_price_J_per_m``; None where
    a gap beyond gap_max_m is infeasible); ``lookup_gap_top_m``: the top of the gap axis of
    the table a DP-Forward step reads."""
    c = config.constraints
    if c.gap_max_price_J_per_m <= 0.0:
        return None
    context = {
        "price_J_per_m": c_double(c.gap_max_price_J_per_m),
        "gap_input_max_m": c_double(measured_gap_max_m(c)),
    }
    if lookup_gap_top_m is not None:
        context["lookup_gap_top_m"] = c_double(lookup_gap_top_m)
    return context


def comfort_context(config: Config) -> dict[str, Any] | None:
    """The profile's command layer as C constants (``INFINITY``: no limit); ``None`` on a
    profile without one (the C then has no layer code)."""
    constraints = config.constraints
    if not has_command_layer(constraints):
        return None

    def limit(value: float) -> str:
        return "INFINITY" if math.isinf(value) else c_double(value)

    decel_at_speed, decel_low_speed = decel_limits_mps2(constraints)
    measurement_steps, actuator_steps = delay_steps(constraints, config.simulation.time_step_s)
    return {
        "limits": has_comfort_limits(constraints),
        "accel_max_mps2": limit(accel_limit_mps2(constraints)),
        "decel_max_mps2": limit(decel_at_speed),
        "decel_max_low_speed_mps2": limit(decel_low_speed),
        "jerk_limited": constraints.jerk_max_mps3 > 0.0,
        "jerk_max_mps3": c_double(constraints.jerk_max_mps3),
        "jerk_max_low_speed_mps3": c_double(constraints.jerk_max_low_speed_mps3),
        "low_speed_mps": c_double(constraints.low_speed_mps),
        "high_speed_mps": c_double(constraints.high_speed_mps),
        "safety": constraints.safety_front_decel_mps2 > 0.0,
        "safety_front_decel_mps2": c_double(constraints.safety_front_decel_mps2),
        "safety_host_decel_mps2": c_double(constraints.safety_host_decel_mps2),
        "safety_reaction_s": c_double(constraints.safety_reaction_s),
        "safety_standstill_gap_m": c_double(
            safety_standstill_gap_m(constraints, config.simulation.time_step_s)
        ),
        "measurement_steps": measurement_steps,
        "actuator_steps": actuator_steps,
        "past_steps": measurement_steps + 2,
        "sent_capacity": max(actuator_steps, 1),
    }


def state_fields(fields: list[str], constraints: ConstraintsConfig, prefix: str) -> list[str]:
    """A step function's state fields, with the comfort limits' where the profile has them."""
    return fields + ([comfort_state_field(prefix)] if has_command_layer(constraints) else [])


def model_fit_hash(models: Models) -> str:
    fit = models.controller.fit
    payload = {
        "coeffs": [float(c) for c in models.controller.coeffs],
        "force_bar_N": fit.force_bar_N,
        "limit_c0_N": fit.limit_c0_N,
        "limit_c1_W": fit.limit_c1_W,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def core_component(env: jinja2.Environment, models: Models, config: Config) -> Component:
    """Types, the controller model in C and the shared sanitising/limits."""
    veh, fit = models.vehicle, models.controller.fit
    fit_hash = model_fit_hash(models)
    pre = symbol_prefix(env)
    source = f"the fitted controller model (fit {fit_hash[:12]})"
    context = {
        "banner": banner(source),
        "fit_hash": fit_hash[:12],
        "mass_kg": c_double(veh.mass_kg),
        "brake_force_max_N": c_double(veh.brake_force_max_N),
        "force_bar_N": c_double(fit.force_bar_N),
        "speed_max_mps": c_double(config.constraints.speed_max_mps),
        "gap_max_m": c_double(config.constraints.gap_max_m),
        "time_step_s": c_double(config.simulation.time_step_s),
        "model_functions": [emit(f) for f in model_c_functions(models, config, pre)],
        "standstill_gap_m": c_double(config.constraints.standstill_gap_m),
        "time_gap_s": c_double(config.constraints.time_gap_s),
        "fallback_decel_mps2": c_double(FALLBACK_DECEL_MPS2),
        "regain_accel_mps2": c_double(regain_accel_mps2(config.constraints)),
        "comfort": comfort_context(config),
        "far_limit": far_limit_context(config),
        "infeasible_J": c_double(INFEASIBLE_COST_J),
        "status_bits": [
            {"macro": f"{pre.upper()}_STATUS_{bit.name}", "value": f"0x{int(bit):02x}u", "doc": doc}
            for bit, doc in STEP_STATUS_DOCS.items()
        ],
        **step_struct_context(pre),
    }
    files = {
        f"{pre}_{name}": render_planned(env, f"ecoacc_{name}.j2", context)
        for name in ("types.h", "model.h", "model.c", "common.h", "common.c")
    }
    return Component("core", Role.CORE, files, source, fit_hash)


def step_struct_context(prefix: str = DEFAULT_PREFIX) -> dict[str, Any]:
    """The fields of ecoacc_input_t / ecoacc_output_t (step_api.STEP_SIGNALS), their comments
    aligned two columns after the longest declaration of both structs."""
    signals = step_api.STEP_SIGNALS
    fields = {
        direction: [
            {"declaration": s.c_declaration, "doc": with_macro_prefix(s.doc, prefix)}
            for s in signals
            if s.direction == direction
        ]
        for direction in ("input", "output")
    }
    width = max(len(s.c_declaration) for s in signals) + 2
    return {"step_fields": fields, "step_field_width": width}


def model_c_functions(models: Models, config: Config, prefix: str) -> list[CFunction]:
    """The controller model's C functions (``<prefix>_road_load_N``, ...), from the CasADi
    form of expressions.py."""
    veh, dt = models.vehicle, config.simulation.time_step_s
    fns = models.controller.casadi_functions
    v, v_next, force = ca.SX.sym("v"), ca.SX.sym("v_next"), ca.SX.sym("force")

    def function(name, inputs, output):
        return ca.Function(name, inputs, [output])

    return [
        CFunction(
            f"{prefix}_road_load_N",
            function("road_load", [v], ex.road_load_N(v, veh)),
            ("speed_mps",),
            ("force_N",),
            "F_road(v) = 0.5 rho C_d A_f v^2 + m g (sin(alpha) + C_r cos(alpha)), N",
        ),
        CFunction(
            f"{prefix}_mean_speed_step_mps",
            function("step", [v, force], ex.mean_speed_step(v, force, veh, dt, ex.CASADI)),
            ("speed_mps", "net_force_N"),
            ("speed_next_mps",),
            "v+ of m (v+ - v) / dt = F - F_road((v + v+) / 2), the root near v+ = v, m/s",
        ),
        CFunction(
            f"{prefix}_net_force_for_speed_N",
            function("force", [v, v_next], ex.net_force_for_speed_N(v, v_next, veh, dt)),
            ("speed_mps", "next_speed_mps"),
            ("force_N",),
            "F = m (v+ - v) / dt + F_road((v + v+) / 2), N",
        ),
        CFunction(
            f"{prefix}_motor_force_max_N",
            fns["force_max_N"],
            ("speed_mps",),
            ("force_N",),
            "F_m,max(v) = min(F_bar, c0 + c1 / max(v, eps)), N",
        ),
        CFunction(
            f"{prefix}_motor_force_min_N",
            fns["force_min_N"],
            ("speed_mps",),
            ("force_N",),
            "F_m,min(v) = -F_m,max(v), N",
        ),
        CFunction(
            f"{prefix}_motor_power_W",
            fns["motor_power_W"],
            ("speed_mps", "motor_force_N"),
            ("power_W",),
            "P_mot = c1 v + c2 v^3 + c3 v^5 + c4 v F_m + c5 v F_m^2 + c6 v^3 F_m, W",
        ),
        CFunction(
            f"{prefix}_optimal_split",
            fns["split"],
            ("speed_mps", "net_force_N"),
            ("motor_force_N", "brake_force_N"),
            "cheapest (F_m, F_b) with F_m - F_b = F, F_m F_b <= 0 under P_mot, N",
        ),
    ]


def table_component(
    env: jinja2.Environment,
    export: TableExport,
    name: str = "value_table",
    description: str = "the DP-Backward value table V(gap, speed, front speed), J",
) -> Component:
    """A table on (gap, speed, front speed) as a static const C array with its trilinear
    lookup: the value table, or DP-I's expected cost-to-go."""
    prefix = symbol(env, name)
    header, source_name = f"{prefix}.h", f"{prefix}.c"
    kind = "DP value table" if name == "value_table" else "DP-I expected cost-to-go table"
    source = f"{kind} {export.source_hash[:12]}"
    context = {
        "banner": banner(source),
        "header_name": header,
        "source_name": source_name,
        "description": description,
        "storage": export.storage,
        "source_hash": export.source_hash[:12],
        "guard": f"{prefix.upper()}_H",
        "macro": prefix.upper(),
        "prefix": prefix,
        "axes": [
            {"min": c_double(a.min), "step": c_double(a.step), "n": a.n, "max": c_double(a.max)}
            for a in export.axes
        ],
        "rom_bytes": export.rom_bytes,
        "infeasible_J": c_double(INFEASIBLE_COST_J),
        "offset": c_double(export.offset_J),
        "scale": c_double(export.scale_J),
        "ctype": export.ctype,
        "count": export.codes.size,
        "data": c_array_body(export.codes.ravel(), export.ctype),
        "split": export.feasible is not None,
    }
    if export.feasible is not None:
        context |= {
            "fine_axes": [
                {"min": c_double(a.min), "step": c_double(a.step), "n": a.n}
                for a in export.feasible.axes
            ],
            "quadratic": [c_double(q) for q in export.quadratic_J],
            "feasible_first": c_array_body(export.feasible.first.ravel(), "int16_t"),
            "feasible_last": c_array_body(export.feasible.last.ravel(), "int16_t"),
        }
    files = {
        header: render_planned(env, "ecoacc_lut.h.j2", context),
        source_name: render_planned(env, "ecoacc_lut.c.j2", context),
    }
    details = {
        "storage": export.storage,
        "rom_bytes": export.rom_bytes,
        "axes": [a.to_dict() for a in export.axes],
    }
    return Component(name, Role.TABLE, files, source, export.source_hash, details)


def _step_export(spec: PolicySpec) -> StepExport:
    """The spec's step-function declaration (the registry's ``export``)."""
    if spec.export is None:
        raise EcoAccError(f"internal: '{spec.name}' has no C step function (PolicySpec.export)")
    return spec.export


def _own_state(step_export: StepExport, prefix: str) -> list[str]:
    """The step function's own state fields: the front-speed trend, or only a step count."""
    if step_export.keeps_front_trend:
        return [trend_state_field(prefix)]
    return [f"uint32_t steps; /* {step_export.steps_state_doc} */"]


def _candidate_deltas(policy: DpForward1Policy | DpForward2Policy) -> tuple[float, float, int]:
    """(first, step, n) of the candidate speed changes, checked to reproduce numpy's arange."""
    deltas = policy.deltas
    first, step = float(deltas[0]), float(deltas[1] - deltas[0])
    rebuilt = first + np.arange(deltas.size) * step
    if not np.array_equal(rebuilt, deltas):
        raise EcoAccError("internal: candidate speeds are not first + i * step exactly")
    return first, step, int(deltas.size)


def dp_policy_component(
    env: jinja2.Environment,
    spec: PolicySpec,
    table: ValueTable,
    export: TableExport,
    models: Models,
    config: Config,
    table_name: str = "value_table",
) -> Component:
    """A DP-Forward policy as a step function over the exported table it reads
    (``export``: V or DP-I's expected cost-to-go, as ``spec.export.table`` says;
    ``table_name`` its component)."""
    kind, step_export = spec.name, _step_export(spec)
    cls = FORWARD_POLICIES[kind]
    policy = export.attach(cls(table, models, config))
    first, step, n = _candidate_deltas(policy)
    prefix = symbol(env, kind)
    fine = policy.fine_offsets
    work = step_export.work_per_step.format(n=n, fine=fine.size)
    context = {
        "banner": banner(f"DP value table {table.content_hash[:12]}"),
        "header_name": f"{prefix}.h",
        "source_name": f"{prefix}.c",
        "description": step_export.description,
        "python_class": cls.__name__,
        "guard": f"{prefix.upper()}_H",
        "prefix": prefix,
        "kind": kind,
        "work_per_step": work,
        "state_fields": state_fields(
            _own_state(step_export, symbol_prefix(env)), config.constraints, symbol_prefix(env)
        ),
        "comfort": comfort_context(config),
        "far_limit": far_limit_context(config, policy.lookup_gap_top_m),
        "table_header": f"{symbol(env, table_name)}.h",
        "table_prefix": symbol(env, table_name),
        "n_candidates": n,
        "delta_min": c_double(first),
        "delta_step": c_double(step),
        "n_fine": int(fine.size),
        "fine_min": c_double(float(fine[0])),
        "fine_step": c_double(policy.fine_step_mps),
        "discount": c_double(table.discount),
        "discount_squared": c_double(table.discount**2),
        "gap_weight": c_double(config.dp.gap_weight_W_per_m),
        "infeasible_J": c_double(INFEASIBLE_COST_J),
        "infeasible_threshold_J": c_double(INFEASIBLE_THRESHOLD_J),
    }
    files = {
        f"{prefix}.h": render_planned(env, "ecoacc_policy.h.j2", pick(context, StepHeaderContext)),
        f"{prefix}.c": render_planned(env, f"ecoacc_{kind}.c.j2", pick(context, DpForwardContext)),
    }
    details = {"candidates": n, "fine_candidates": int(fine.size), "table": table_name}
    return Component(
        kind,
        Role.STEP_FUNCTION,
        files,
        f"DP value table {table.content_hash[:12]}",
        table.content_hash,
        details,
    )


def network_component(
    env: jinja2.Environment, net: CNetwork, onnx_path: Path, description: str
) -> Component:
    """An ONNX network as plain C inference."""
    prefix = symbol(env, f"net_{c_identifier(net.name)}")
    header, source_name = f"{prefix}.h", f"{prefix}.c"
    constants = []
    for name, values in net.constants.items():
        stored = _padded_constant(net, name, values)
        constants.append(
            (
                name,
                {
                    "size": stored.size,
                    "body": c_array_body(stored.ravel(), "float"),
                    "doc": _constant_doc(net, name, values),
                },
            )
        )
    ops = []
    for op in net.ops:
        params = dict(op.params)
        if op.kind == "clip":
            params["low_c"], params["high_c"] = c_float(params["low"]), c_float(params["high"])
        ops.append(
            {"kind": op.kind, "out": op.out, "inputs": op.inputs, "size": op.size, "params": params}
        )
    context = {
        "banner": banner(f"ONNX model {onnx_path.name}"),
        "header_name": header,
        "source_name": source_name,
        "description": description,
        "onnx_file": onnx_path.name,
        "net": net,
        "guard": f"{prefix.upper()}_H",
        "macro": prefix.upper(),
        "prefix": prefix,
        "inputs_doc": net.metadata.get("inputs", f"{net.n_inputs} values"),
        "outputs_doc": net.metadata.get("outputs", f"{net.n_outputs} values"),
        "constants": constants,
        "ops": ops,
        "buffers": [b for b in net.buffers.values() if b.name != net.input_name],
    }
    files = {
        header: render_planned(env, "ecoacc_net.h.j2", context),
        source_name: render_planned(env, "ecoacc_net.c.j2", context),
    }
    details = {
        "macs": net.macs,
        "weight_bytes": net.weight_bytes,
        "inputs": net.n_inputs,
        "outputs": net.n_outputs,
    }
    return Component(
        f"net_{net.name}",
        Role.NETWORK,
        files,
        onnx_path.name,
        net.model_hash,
        details,
    )


#: The generated sigmoid's block of values where the target has a vector unit: each of its
#: operations is a loop over this many lanes (two SSE vectors), which gcc -O2 vectorises.
SIGMOID_LANES = 8
#: The uint16 code of an infeasible table entry.
INFEASIBLE_CODE = 0xFFFF


def runtime_component(env: jinja2.Environment, tables: bool, networks: bool) -> Component:
    """The C runtime the artefacts call: the table lookup (``tables``), the network layers
    (``networks``); ``None``-free: an export without either has no runtime files."""
    pre = symbol_prefix(env)
    banner_text = banner("the export's runtime")
    files = {}
    if tables:
        context = {"banner": banner_text, "sentinel": INFEASIBLE_CODE}
        for ext in ("h", "c"):
            template = f"ecoacc_runtime_table.{ext}.j2"
            files[f"{pre}_runtime_table.{ext}"] = render_planned(env, template, context)
    if networks:
        context = {
            "banner": banner_text,
            "vector_lanes": VECTOR_LANES,
            "vectors_per_block": VECTORS_PER_BLOCK,
            "sigmoid": sigmoid_constants(),
        }
        for ext in ("h", "c"):
            template = f"ecoacc_runtime_net.{ext}.j2"
            files[f"{pre}_runtime_net.{ext}"] = render_planned(env, template, context)
    return Component("runtime", Role.RUNTIME, files, "templates", "")


def sigmoid_constants() -> dict[str, Any]:
    """The literals of the runtime's sigmoid."""
    return {
        "lanes": SIGMOID_LANES,
        "clamp": c_float(activations.SIGMOID_CLAMP),
        "log2e": c_float(activations.LOG2E),
        "ln2_hi": c_float(activations.LN2_HI),
        "ln2_lo": c_float(activations.LN2_LO),
        "poly": [c_float(c) for c in activations.EXP_POLY],
        "k_min": activations.K_MIN,
        "k_max": activations.K_MAX,
        "pow2": c_array_body(
            np.ldexp(1.0, np.arange(activations.K_MIN, activations.K_MAX + 1)), "float"
        ),
    }


def _padded_constant(net: CNetwork, name: str, values: np.ndarray) -> np.ndarray:
    """A Gemm's weights and bias as the C stores them: columns padded with zeros to the
    vector width (``stride``); every other constant as it is."""
    for op in net.ops:
        if op.kind == "gemm" and name in (op.params["w"], op.params["b"]):
            pad = op.params["stride"] - op.size
            widths = ((0, 0), (0, pad)) if values.ndim == 2 else ((0, pad),)
            return np.pad(values, widths)
    return values


def _constant_doc(net: CNetwork, name: str, values: np.ndarray) -> str:
    for op in net.ops:
        stride, pad = op.params.get("stride"), op.params.get("stride", 0) - op.size
        padding = f", {pad} zero columns pad it to whole vectors" if pad > 0 else ""
        if op.params.get("w") == name:
            return f"Gemm weights, input-major [{op.params['k']}][{stride}]{padding}"
        if op.params.get("b") == name:
            return f"Gemm bias [{stride}]{padding}"
        if op.params.get("table") == name:
            return f"Gather table [{values.size}] (action levels)"
        if op.params.get("c") == name:
            return f"{op.kind.split('_')[0]} constant [{values.size}]"
    return f"constant [{values.size}]"


def rl_policy_component(
    env: jinja2.Environment, spec: PolicySpec, net: CNetwork, config: Config
) -> Component:
    """An RL agent's step function (DQN, DDPG, ...) around its exported policy network."""
    algo, step_export = spec.name, _step_export(spec)
    prefix = symbol(env, algo)
    net_prefix = symbol(env, f"net_{c_identifier(net.name)}")
    ranges = json.loads(net.metadata["input_ranges"])
    names = ("gap_m", "speed_mps", "front_speed_mps", "front_speed_change_mps")
    context = {
        "banner": banner(f"ONNX model of {algo} ({net.model_hash[:12]})"),
        "header_name": f"{prefix}.h",
        "source_name": f"{prefix}.c",
        "description": step_export.description,
        "guard": f"{prefix.upper()}_H",
        "prefix": prefix,
        "kind": algo,
        "work_per_step": f"one network inference ({net.macs} multiply-accumulates)",
        "state_fields": state_fields(
            _own_state(step_export, symbol_prefix(env)), config.constraints, symbol_prefix(env)
        ),
        "comfort": comfort_context(config),
        "net_header": f"{net_prefix}.h",
        "net_prefix": net_prefix,
        "net_macro": net_prefix.upper(),
        "obs_low": [c_float(ranges[n][0]) for n in names],
        "obs_high": [c_float(ranges[n][1]) for n in names],
    }
    files = {
        f"{prefix}.h": render_planned(env, "ecoacc_policy.h.j2", pick(context, StepHeaderContext)),
        f"{prefix}.c": render_planned(env, "ecoacc_rl_policy.c.j2", pick(context, RlPolicyContext)),
    }
    return Component(
        algo,
        Role.STEP_FUNCTION,
        files,
        f"net_{net.name}",
        net.model_hash,
        {"network": f"net_{net.name}"},
    )


def adp_policy_component(
    env: jinja2.Environment,
    spec: PolicySpec,
    net: CNetwork,
    value_fn: Any,
    models: Models,
    config: Config,
) -> Component:
    """ADP-Forward as a step function around the exported value network."""
    # deferred: torch, onnxruntime (adp)
    from ..adp.controller import AdpForwardPolicy

    step_export = _step_export(spec)
    policy = AdpForwardPolicy(value_fn, models, config)
    prefix = symbol(env, spec.name)
    net_prefix = symbol(env, f"net_{c_identifier(net.name)}")
    adp = config.adp
    context = {
        "banner": banner(f"ONNX model of the ADP value network ({net.model_hash[:12]})"),
        "header_name": f"{prefix}.h",
        "source_name": f"{prefix}.c",
        "description": step_export.description,
        "guard": f"{prefix.upper()}_H",
        "prefix": prefix,
        "work_per_step": (
            f"{policy.sequences_per_step} look-ahead sequences, one network inference "
            f"({net.macs} multiply-accumulates) each"
        ),
        "state_fields": state_fields(
            _own_state(step_export, symbol_prefix(env)), config.constraints, symbol_prefix(env)
        ),
        "comfort": comfort_context(config),
        "net_header": f"{net_prefix}.h",
        "net_prefix": net_prefix,
        "steps": policy.steps,
        "points": policy.points,
        "levels": policy.levels,
        "sequences": policy.points**policy.steps,
        "refine_sequences": 3**policy.steps,
        "max_down": c_double(policy.max_down_mps),
        "max_down_low_speed": c_double(policy.max_down_low_speed_mps),
        "max_up": c_double(policy.max_up_mps),
        "low_speed": c_double(config.constraints.low_speed_mps),
        "discount_pow": [c_double(policy.discount**k) for k in range(policy.steps + 1)],
        "gap_weight_dt": c_double(config.dp.gap_weight_W_per_m * policy.dt),
        "safety_front": c_double(adp.safety_front_decel_mps2),
        "safety_host": c_double(adp.safety_host_decel_mps2),
        "standstill_gap": c_double(config.constraints.standstill_gap_m),
        "far_limit": far_limit_context(config),
    }
    files = {
        f"{prefix}.h": render_planned(env, "ecoacc_policy.h.j2", pick(context, StepHeaderContext)),
        f"{prefix}.c": render_planned(env, "ecoacc_adp.c.j2", pick(context, AdpContext)),
    }
    details = {"network": f"net_{net.name}", "sequences_per_step": policy.sequences_per_step}
    return Component(
        spec.name, Role.STEP_FUNCTION, files, f"net_{net.name}", net.model_hash, details
    )


def hil_component(env: jinja2.Environment, dbc_path: Path, policies: list[str]) -> Component:
    """CAN pack/unpack (cantools, from the DBC), E2E protection and the Linux ECU program."""
    layout = CanLayout(dbc_path)
    can = symbol(env, "can")
    header, source, _, _ = generate(
        layout.db, can, f"{can}.h", f"{can}.c", "fuzz.c", use_round=True
    )
    fields, range_macros = ecu_signal_context(layout, dbc_path)
    banner_text = banner(f"hil/ecoacc.dbc ({layout.sha256[:12]})")
    context = {
        "banner": banner_text,
        "policies": policies,
        "state_id": f"0x{layout.state.frame_id:03X}",
        "command_id": f"0x{layout.command.frame_id:03X}",
        "plan_id": f"0x{layout.plan.frame_id:03X}",
        "range_macros": range_macros,
        "plan_steps": PLAN_STEPS,
        "status_fallback": f"0x{int(Status.FALLBACK):02X}u",
        "e2e": e2e_context(layout),
    }
    files = {
        f"{can}.h": RenderedFile(_cantools_text(header, banner_text, symbol_prefix(env))),
        f"{can}.c": RenderedFile(_cantools_text(source, banner_text, symbol_prefix(env))),
        f"{symbol(env, 'e2e')}.h": render_planned(env, "ecoacc_e2e.h.j2", context),
        f"{symbol(env, 'e2e')}.c": render_planned(env, "ecoacc_e2e.c.j2", context),
        "ecu/ecu_config.h": render_planned(env, "ecu_config.h.j2", context),
        "ecu/ecu_rx.h": render_planned(env, "ecu_rx.h.j2", {"banner": banner_text}),
        "ecu/ecu_rx.c": render_planned(
            env, "ecu_rx.c.j2", {"banner": banner_text, "plan_steps": PLAN_STEPS, **fields}
        ),
        "ecu/ecu_main.c": render_planned(env, "ecu_main.c.j2", {"banner": banner_text}),
    }
    details = {
        "state_id": layout.state.frame_id,
        "command_id": layout.command.frame_id,
        "plan_id": layout.plan.frame_id,
        "signal_scales": layout.signal_scales(),
    }
    return Component(
        "hil",
        Role.HIL,
        files,
        "hil/ecoacc.dbc",
        layout.sha256,
        details,
    )


def can_symbol(name: str) -> str:
    """cantools' C name of a DBC message or signal: EcoAccCommandPlan -> eco_acc_command_plan."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def ecu_signal_context(
    layout: CanLayout, dbc_path: Path
) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """How the ECU maps the step's signals (step_api.STEP_SIGNALS) to the DBC's: the state
    fields it decodes, the command fields it packs (real ones clamped to the signal's range,
    integers masked to its width), the plan's fields; and the range macros of ecu_config.h."""
    macros: list[tuple[str, str]] = []
    state = [_ecu_field(layout.state, s) for s in layout.signals(layout.state)]
    command = [
        _ecu_field(layout.command, s, "ECU_", macros) for s in layout.signals(layout.command)
    ]
    plan = []
    for s in layout.plan_signals():
        slots = [g for g in layout.plan.signals if re.fullmatch(rf"{s.can_signal}\d+", g.name)]
        if len(slots) != PLAN_STEPS:
            raise EcoAccError(
                f"{dbc_path}: the plan frame has {len(slots)} {s.can_signal} slots, "
                f"not {PLAN_STEPS}"
            )
        plan.append(_ecu_field(layout.plan, s, "ECU_PLAN_", macros, slot="1"))
    return {
        "state_fields": state,
        "command_fields": command,
        "plan_fields": plan,
        "bridged_fields": [s.name for s in layout.signals(layout.state) if s.is_real],
    }, macros


def _ecu_field(
    message,
    signal: step_api.StepSignal,
    macro_prefix: str = "",
    macros: list[tuple[str, str]] | None = None,
    slot: str = "",
) -> dict[str, Any]:
    """One step field and its CAN signal for the ECU's C; a real command's range bounds are
    macros ``<prefix><SIGNAL>_MIN_<unit>`` (appended to ``macros``), or 0.0 for a zero one."""
    dbc_signal = message.get_signal_by_name(signal.can_signal + slot)
    field = {"field": signal.name, "member": can_symbol(signal.can_signal), "real": signal.is_real}
    if macros is None:
        return field
    if not signal.is_real:
        field["mask"] = f"0x{(1 << dbc_signal.length) - 1:X}u"
        field["c_type"] = f"uint{max(8, 1 << (dbc_signal.length - 1).bit_length())}_t"
        return field
    unit = signal.name.rsplit("_", 1)[1]
    for key, bound, value in (
        ("low", "MIN", dbc_signal.minimum),
        ("high", "MAX", dbc_signal.maximum),
    ):
        if value == 0:
            field[key] = "0.0"
            continue
        name = f"{macro_prefix}{can_symbol(signal.can_signal).upper()}_{bound}_{unit}"
        macros.append((name, c_double(value)))
        field[key] = name
    return field


def e2e_context(layout) -> dict[str, Any]:
    """E2E Profile 1's constants (ecoacc_codegen/can/e2e.py) and each message's DBC config."""

    return {
        "poly": e2e.CRC8_POLY,
        "crc8_init": e2e.CRC8_INIT,
        "crc8_xor_out": e2e.CRC8_XOR_OUT,
        "start": e2e.P01_CRC_START,
        "xor_out": e2e.P01_CRC_XOR_OUT,
        "max_counter": e2e.P01_MAX_COUNTER,
        "frame_bytes": e2e.P01_FRAME_BYTES,
        "e_ok": e2e.E2E_E_OK,
        "e_inputerr_wrong": e2e.E2E_E_INPUTERR_WRONG,
        "modes": [(m.name, int(m)) for m in e2e.DataIdMode],
        "statuses": [(s.name, int(s)) for s in e2e.P01Status],
        "usable": [s.name for s in e2e.USABLE_STATUSES],
        "messages": [
            {
                "name": name,
                "symbol": can_symbol(name),
                "macro": can_symbol(name).upper(),
                "frame_id": layout.db.get_message_by_name(name).frame_id,
                "data_id": f"0x{config.data_id:04X}",
                "mode": config.data_id_mode.name,
                "max_delta_counter_init": config.max_delta_counter_init,
                "max_no_new_or_repeated_data": config.max_no_new_or_repeated_data,
                "sync_counter_init": config.sync_counter_init,
            }
            for name, config in layout.e2e.items()
        ],
    }


def _cantools_text(text: str, first_line: str, prefix: str) -> str:
    """cantools' file with ``first_line`` first, the DBC comments' macros named by ``prefix``
    and no generation time (cantools stamps it in: replaced, for reproducible output)."""
    lines = [
        " * @brief This file was generated by cantools from hil/ecoacc.dbc (no timestamp)."
        if "was generated by cantools" in line
        else line
        for line in text.splitlines()
    ]
    return with_macro_prefix(first_line + "\n" + "\n".join(lines) + "\n", prefix)
