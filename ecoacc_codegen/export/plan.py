"""The export plan: which template renders which file(s), from which typed context.

Every file the exporter writes from a template is rendered through :func:`render_planned`,
which refuses a template that is not in :data:`EXPORT_PLAN` and a context whose keys are
not exactly its :class:`~typing.TypedDict`'s. ``manifest.json`` records each file's
template, and ``templates/README.md`` is this table in prose (a test keeps them equal).
"""

import fnmatch
from dataclasses import dataclass
from typing import Any, NotRequired, TypedDict

import jinja2

from ..errors import EcoAccError
from ..policies import PolicyKind, exported_names, names_of
from .render import render


class CoreContext(TypedDict):
    banner: str
    fit_hash: str
    mass_kg: str
    brake_force_max_N: str
    force_bar_N: str
    speed_max_mps: str
    gap_max_m: str
    time_step_s: str
    model_functions: list[Any]  # emitted C functions of the controller model
    standstill_gap_m: str
    time_gap_s: str
    fallback_decel_mps2: str
    regain_accel_mps2: str
    infeasible_J: str
    status_bits: list[dict[str, str]]  # macro, value, doc
    step_fields: dict[str, list[dict[str, str]]]  # input/output: declaration, doc
    step_field_width: int  # the column of the fields' comments
    comfort: dict[str, Any] | None  # the comfort limits (None: the profile has none)
    far_limit: dict[str, str] | None  # the priced far limit (None: beyond gap_max infeasible)


class TableContext(TypedDict):
    banner: str
    header_name: str
    source_name: str
    description: str
    storage: str
    source_hash: str
    guard: str
    macro: str
    prefix: str
    axes: list[dict[str, Any]]
    rom_bytes: int
    infeasible_J: str
    offset: str
    scale: str
    ctype: str
    count: int
    data: str
    split: bool
    fine_axes: NotRequired[list[dict[str, Any]]]  # split layout only
    quadratic: NotRequired[list[str]]
    feasible_first: NotRequired[str]
    feasible_last: NotRequired[str]


class StepHeaderContext(TypedDict):
    banner: str
    header_name: str
    description: str
    guard: str
    prefix: str
    work_per_step: str
    state_fields: list[str]


class DpForwardContext(TypedDict):
    banner: str
    header_name: str
    source_name: str
    description: str
    python_class: str
    prefix: str
    work_per_step: str
    table_header: str
    table_prefix: str
    n_candidates: int
    delta_min: str
    delta_step: str
    n_fine: int
    fine_min: str
    fine_step: str
    discount: str
    discount_squared: str
    gap_weight: str
    infeasible_threshold_J: str
    comfort: dict[str, Any] | None  # the comfort limits (None: the profile has none)
    far_limit: dict[str, str] | None  # the priced far limit (None: beyond gap_max infeasible)


class AdpContext(TypedDict):
    banner: str
    header_name: str
    source_name: str
    description: str
    prefix: str
    work_per_step: str
    net_header: str
    net_prefix: str
    steps: int
    points: int
    levels: int
    sequences: int
    refine_sequences: int
    max_down: str
    max_down_low_speed: str
    max_up: str
    low_speed: str
    discount_pow: list[str]
    gap_weight_dt: str
    safety_host: str
    safety_front: str
    standstill_gap: str
    comfort: dict[str, Any] | None  # the comfort limits (None: the profile has none)
    far_limit: dict[str, str] | None  # the priced far limit (None: beyond gap_max infeasible)


class RlPolicyContext(TypedDict):
    banner: str
    header_name: str
    source_name: str
    description: str
    prefix: str
    kind: str  # dqn or ddpg
    net_header: str
    net_prefix: str
    net_macro: str
    obs_low: list[str]
    obs_high: list[str]
    comfort: dict[str, Any] | None  # the comfort limits (None: the profile has none)


class NetworkContext(TypedDict):
    banner: str
    header_name: str
    source_name: str
    description: str
    guard: str
    macro: str
    prefix: str
    net: Any  # the parsed ONNX network (onnx_c.CNetwork)
    onnx_file: str
    constants: list[Any]
    buffers: list[Any]
    ops: list[Any]
    inputs_doc: str
    outputs_doc: str


class RuntimeTableContext(TypedDict):
    banner: str
    sentinel: int  # the uint16 code of an infeasible entry


class RuntimeNetContext(TypedDict):
    banner: str
    vector_lanes: int  # floats per stored column vector of a Gemm
    vectors_per_block: int  # vectors of a wide Gemm block (sums in registers)
    sigmoid: dict[str, Any]  # the sigmoid's literals


class CanContext(TypedDict):
    banner: str
    policies: list[str]
    state_id: str
    command_id: str
    plan_id: str
    range_macros: list[tuple[str, str]]  # the command signals' ranges: (macro, value)
    plan_steps: int
    status_fallback: str
    e2e: dict[str, Any]  # E2E Profile 1's constants and each message's DBC configuration


class BannerContext(TypedDict):
    banner: str


class EcuRxContext(TypedDict):
    banner: str
    state_fields: list[dict[str, Any]]  # step input <- state signal: field, member, real
    command_fields: list[dict[str, Any]]  # step output -> command signal, with its bounds
    plan_fields: list[dict[str, Any]]  # the real outputs each plan slot carries
    bridged_fields: list[str]  # the real inputs interpolated over lost frames
    plan_steps: int


class FuzzStepContext(TypedDict):
    banner: str
    policy: str


class FuzzNetContext(TypedDict):
    banner: str
    net: Any


class BuildContext(TypedDict):
    banner: str
    version: str
    sources: list[str]
    policies: list[str]
    networks: list[Any]
    has_table: bool
    fuzz_targets: list[str]
    check_sources: list[str]
    has_ecu: bool


class ReadmeContext(TypedDict):
    version: str
    files: list[Any]
    time_step_s: float


class NoContext(TypedDict):
    pass


class CMakeContext(TypedDict):
    banner: str
    prefix: str  # the library, its package and its namespace
    macro: str
    version: str
    sources: list[str]
    headers: list[str]


class FmuContext(TypedDict):
    banner: str
    prefix: str
    PREFIX: str
    policy: str
    model_identifier: str
    wrapper_name: str
    token: str
    description: str
    generation_tool: str
    step_size_s: str
    step_refused_bit: str
    status_texts: list[Any]
    start: dict[str, str]
    variables: list[Any]
    units: list[dict[str, str]]
    log_categories: list[Any]
    sources: list[str]
    compiler_options: str


@dataclass(frozen=True)
class PlanEntry:
    """One template: the files it renders (a pattern) and the context it renders from."""

    template: str
    outputs: tuple[str, ...]  # fnmatch patterns of the output file(s), in the export folder
    context: type
    purpose: str


_STEP = tuple(f"ecoacc_{name}" for name in exported_names())
_RL = tuple(f"ecoacc_{name}.c" for name in names_of(PolicyKind.POLICY_NETWORK))
_TABLES = ("ecoacc_value_table", "ecoacc_dp1_expected")

EXPORT_PLAN: tuple[PlanEntry, ...] = (
    PlanEntry("ecoacc_types.h.j2", ("ecoacc_types.h",), CoreContext, "the step API types"),
    PlanEntry("ecoacc_model.h.j2", ("ecoacc_model.h",), CoreContext, "the controller model"),
    PlanEntry("ecoacc_model.c.j2", ("ecoacc_model.c",), CoreContext, "the controller model"),
    PlanEntry("ecoacc_common.h.j2", ("ecoacc_common.h",), CoreContext, "what every step shares"),
    PlanEntry("ecoacc_common.c.j2", ("ecoacc_common.c",), CoreContext, "what every step shares"),
    PlanEntry(
        "ecoacc_runtime_table.h.j2",
        ("ecoacc_runtime_table.h",),
        RuntimeTableContext,
        "the runtime's table lookup",
    ),
    PlanEntry(
        "ecoacc_runtime_table.c.j2",
        ("ecoacc_runtime_table.c",),
        RuntimeTableContext,
        "the runtime's table lookup",
    ),
    PlanEntry(
        "ecoacc_runtime_net.h.j2",
        ("ecoacc_runtime_net.h",),
        RuntimeNetContext,
        "the runtime's network layers",
    ),
    PlanEntry(
        "ecoacc_runtime_net.c.j2",
        ("ecoacc_runtime_net.c",),
        RuntimeNetContext,
        "the runtime's network layers",
    ),
    PlanEntry("ecoacc_lut.h.j2", tuple(f"{t}.h" for t in _TABLES), TableContext, "a table's data"),
    PlanEntry("ecoacc_lut.c.j2", tuple(f"{t}.c" for t in _TABLES), TableContext, "a table's data"),
    PlanEntry(
        "ecoacc_policy.h.j2", tuple(f"{p}.h" for p in _STEP), StepHeaderContext, "a step API"
    ),
    PlanEntry("ecoacc_dp1.c.j2", ("ecoacc_dp1.c",), DpForwardContext, "DP-Forward I"),
    PlanEntry("ecoacc_dp2.c.j2", ("ecoacc_dp2.c",), DpForwardContext, "DP-Forward II"),
    PlanEntry("ecoacc_adp.c.j2", ("ecoacc_adp.c",), AdpContext, "ADP-Forward"),
    PlanEntry("ecoacc_rl_policy.c.j2", _RL, RlPolicyContext, "a DQN or DDPG policy"),
    PlanEntry("ecoacc_net.h.j2", ("ecoacc_net_*.h",), NetworkContext, "an ONNX network"),
    PlanEntry("ecoacc_net.c.j2", ("ecoacc_net_*.c",), NetworkContext, "an ONNX network"),
    PlanEntry("ecoacc_e2e.h.j2", ("ecoacc_e2e.h",), CanContext, "E2E protection"),
    PlanEntry("ecoacc_e2e.c.j2", ("ecoacc_e2e.c",), CanContext, "E2E protection"),
    PlanEntry("ecu_config.h.j2", ("ecu/ecu_config.h",), CanContext, "the ECU's generated part"),
    PlanEntry("ecu_rx.h.j2", ("ecu/ecu_rx.h",), BannerContext, "the ECU's receive path"),
    PlanEntry("ecu_rx.c.j2", ("ecu/ecu_rx.c",), EcuRxContext, "the ECU's receive path"),
    PlanEntry("ecu_main.c.j2", ("ecu/ecu_main.c",), BannerContext, "the ECU program (plain C)"),
    PlanEntry("fuzz_step.c.j2", ("fuzz/fuzz_*.c",), FuzzStepContext, "a step function's fuzzer"),
    PlanEntry("fuzz_net.c.j2", ("fuzz/fuzz_net_*.c",), FuzzNetContext, "a network's fuzzer"),
    PlanEntry(
        "fuzz_ecu_rx.c.j2", ("fuzz/fuzz_ecu_rx.c",), BannerContext, "the ECU receive path's fuzzer"
    ),
    PlanEntry("harness.c.j2", ("harness.c",), BuildContext, "the host test harness"),
    PlanEntry("Makefile.j2", ("Makefile",), BuildContext, "the build"),
    PlanEntry(
        "cppcheck-suppressions.txt",
        ("cppcheck-suppressions.txt",),
        NoContext,
        "the MISRA deviations",
    ),
    PlanEntry("README.md.j2", ("README.md",), ReadmeContext, "the export's README"),
    PlanEntry("CMakeLists.txt.j2", ("CMakeLists.txt",), CMakeContext, "a CMake package"),
    PlanEntry("fmu_fmi3.c.j2", ("*_fmi3.c",), FmuContext, "an FMU's FMI 3.0 wrapper"),
    PlanEntry("fmu_fmi2.c.j2", ("*_fmi2.c",), FmuContext, "an FMU's FMI 2.0 wrapper"),
    PlanEntry(
        "fmu_model_description_fmi3.xml.j2",
        ("modelDescription.xml",),
        FmuContext,
        "an FMI 3.0 FMU's model description",
    ),
    PlanEntry(
        "fmu_model_description_fmi2.xml.j2",
        ("modelDescription.xml",),
        FmuContext,
        "an FMI 2.0 FMU's model description",
    ),
    PlanEntry(
        "fmu_build_description.xml.j2",
        ("sources/buildDescription.xml",),
        FmuContext,
        "an FMI 3.0 source FMU's build description",
    ),
)
PLAN_BY_TEMPLATE = {entry.template: entry for entry in EXPORT_PLAN}


@dataclass(frozen=True)
class RenderedFile:
    """A file's text and the template it came from (None: not from a template)."""

    text: str
    template: str | None = None


def render_planned(env: jinja2.Environment, template: str, context: dict[str, Any]) -> RenderedFile:
    """Render ``template`` from ``context``, both checked against the plan."""
    entry = PLAN_BY_TEMPLATE.get(template)
    if entry is None:
        raise EcoAccError(f"internal: template {template} is not in the export plan")
    check_context(entry, context)
    return RenderedFile(render(env, template, **context), template)


def pick(context: dict[str, Any], typed: type) -> dict[str, Any]:
    """The keys of ``typed`` (a TypedDict) out of a larger context."""
    keys = set(typed.__required_keys__) | set(typed.__optional_keys__)
    return {k: v for k, v in context.items() if k in keys}


def check_context(entry: PlanEntry, context: dict[str, Any]) -> None:
    """The context's keys are the TypedDict's: every required one, nothing else."""
    required = set(entry.context.__required_keys__)
    allowed = required | set(entry.context.__optional_keys__)
    missing, unknown = required - set(context), set(context) - allowed
    if missing or unknown:
        raise EcoAccError(
            f"internal: {entry.template} context: missing {sorted(missing)}, "
            f"unknown {sorted(unknown)}"
        )


def check_output_name(template: str, output: str) -> None:
    """An output file is named as the plan says for its template."""
    if not any(fnmatch.fnmatchcase(output, p) for p in PLAN_BY_TEMPLATE[template].outputs):
        raise EcoAccError(f"internal: {template} rendered {output}, not the plan's outputs")
