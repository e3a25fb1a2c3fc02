"""Every policy, declared once: its name, title, kind, artefact and how it is built.

The report's rows, ``ecoacc evaluate --policy``, the pipeline's learned artefacts, the
exporter's step functions and the CLI's algorithm lists are all read from
:data:`REGISTRY`. Adding a policy is one :class:`PolicySpec` here plus its own modules.
The packages that implement policies (dp, adp, rl) load torch, SB3 and numba, so they
are imported when a policy is built, not when the CLI starts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from ..config import Config, ConstraintsConfig
from ..cycles import DriveCycle, select_training_cycles
from ..errors import EcoAccError
from ..model import Models
from ..simulation.comfort import with_comfort_limits, without_safety_check
from ..simulation.policy import IdmPolicy, Policy


class PolicyKind(StrEnum):
    """What a policy is: it decides how it is evaluated, trained and exported."""

    REFERENCE = "reference"  # the front vehicle's own run
    BASELINE = "baseline"  # a conventional ACC
    TABLE_LOOKAHEAD = "table look-ahead"  # DP-Forward on the DP value table
    VALUE_NETWORK = "value-network look-ahead"  # ADP-Forward on the value network
    POLICY_NETWORK = "policy network"  # a trained RL agent's ONNX policy
    BOUND = "bound"  # full preview of the cycle: not deployable


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory may use to build its controller."""

    models: Models
    config: Config
    cycle: DriveCycle  # the cycle to be driven (leave-one-out training drops it; oracle reads it)
    protocol: str = "paper"
    artifacts_dir: Path = Path("artifacts")
    progress: bool = True


PolicyFactory = Callable[[PolicyContext], Policy]


@dataclass(frozen=True)
class Artefact:
    """How a learned policy's artefact is found or trained (paths of its ONNX model)."""

    #: the training sets needed to evaluate these cycles (one model each)
    training_sets: Callable[[Config, Sequence[str]], list[tuple[str, ...]]]
    find: Callable[[Config, Models, tuple[str, ...], Path], Path | None]
    train: Callable[[Config, Models, tuple[str, ...], Path], Path]
    train_command: str  # what a user runs to train it


class ExportTable(StrEnum):
    """The exported table a table look-ahead step function reads."""

    VALUE = "value"  # the value table V
    EXPECTED = "expected"  # DP-I's expected cost-to-go E over the front-speed chain


@dataclass(frozen=True)
class StepExport:
    """How ``ecoacc-export`` writes a policy's C step function. The policy's kind picks the
    builder (``export.exporter``: table look-ahead, value network, policy network); these
    are what differ within a kind."""

    description: str  # the step function's one-line summary (its C header)
    #: table look-ahead: the work per step, formatted with ``n`` (candidate speed changes)
    #: and ``fine`` (the fine candidates around the best)
    work_per_step: str = ""
    table: ExportTable = ExportTable.VALUE  # table look-ahead: the table it reads
    #: None: the state keeps the front-speed trend; else the doc of its one field, a step count
    steps_state_doc: str | None = None
    #: the C extrapolates the front speed linearly (needs ``[dp] front_predictor = 'linear'``)
    predicts_front: bool = False
    network_description: str = ""  # network kinds: the exported network's description
    network_outputs: int = 1  # policy network: its outputs (one force level, or (F_m, F_b))

    @property
    def keeps_front_trend(self) -> bool:
        """Its state holds the front-speed trend (restarted at an invalid input)."""
        return self.steps_state_doc is None


@dataclass(frozen=True)
class PolicySpec:
    name: str
    title: str  # the report's row title
    kind: PolicyKind
    description: str  # ``ecoacc evaluate --help``
    build: PolicyFactory | None  # None: the reference, run by ``simulate_front``
    artefact: Artefact | None = None  # learned policies only
    export: StepExport | None = None  # its C step function (``ecoacc-export``); None: none

    @property
    def exported(self) -> bool:
        """Whether ``ecoacc-export`` writes a C step function for it."""
        return self.export is not None


# --- factories -----------------------------------------------------------------------


def _idm(ctx: PolicyContext) -> Policy:
    return IdmPolicy(ctx.config.idm, ctx.models, ctx.config.simulation.time_step_s)


def _training_cycles(ctx: PolicyContext) -> tuple[str, ...]:
    from ..dp.table import training_cycles  # deferred: dp loads numba's compiled kernels

    return training_cycles(ctx.config, ctx.cycle.name)


def _value_table(ctx: PolicyContext):  # deferred: dp loads numba's compiled kernels
    from ..dp.table import ensure_value_table

    return ensure_value_table(
        ctx.config, ctx.models, _training_cycles(ctx), ctx.artifacts_dir / "dp", ctx.progress
    )


def _forward(name: str) -> PolicyFactory:
    def factory(ctx: PolicyContext) -> Policy:
        from ..dp.policies import FORWARD_POLICIES, DpForward2Policy  # deferred: numba

        if ctx.config.dp.front_chain == "speed-accel":
            return _forward_on_accel_chain(name, ctx)
        table = _value_table(ctx)
        if name == DpForward2Policy.name:  # its front predictor is fitted on the same set
            return DpForward2Policy(table, ctx.models, ctx.config, _training_cycles(ctx))
        return FORWARD_POLICIES[name](table, ctx.models, ctx.config)

    return factory


def _forward_on_accel_chain(name: str, ctx: PolicyContext) -> Policy:
    """DP-I or DP-II on the (v_f, a_f) chain's table (``[dp] front_chain = "speed-accel"``)."""
    from ..dp.accel_chain import (  # deferred: numba
        AccelChainDp1,
        AccelChainDp2,
        ensure_accel_chain_table,
    )

    train = _training_cycles(ctx)
    folder = ctx.artifacts_dir / "dp"
    table = ensure_accel_chain_table(ctx.config, ctx.models, train, folder, ctx.progress)
    if name == AccelChainDp2.name:  # its front predictor is fitted on the same set
        return AccelChainDp2(table, ctx.models, ctx.config, train)
    return AccelChainDp1(table, ctx.models, ctx.config)


def _oracle(ctx: PolicyContext) -> Policy:
    from ..dp.oracle import OraclePolicy, solve_oracle  # deferred: numba

    solution = solve_oracle(ctx.cycle, ctx.models, ctx.config, ctx.protocol, ctx.progress)
    return OraclePolicy(solution, ctx.models, ctx.config)


def _adp(ctx: PolicyContext) -> Policy:
    from ..adp.artifact import ensure_adp_model  # deferred: torch, onnxruntime
    from ..adp.controller import AdpForwardPolicy
    from ..dp.table import training_cycles

    train = training_cycles(ctx.config, ctx.cycle.name)
    value_fn = ensure_adp_model(ctx.config, ctx.models, train, ctx.artifacts_dir, ctx.progress)
    return AdpForwardPolicy(value_fn, ctx.models, ctx.config, train_cycles=train)


def _rl(algo: str) -> PolicyFactory:
    def factory(ctx: PolicyContext) -> Policy:
        from ..rl.artifact import ensure_rl_model  # deferred: torch, SB3
        from ..rl.policy import RlPolicy

        rl = ctx.config.rl
        train = select_training_cycles(rl.train_cycles, rl.training, ctx.cycle.name)
        model = ensure_rl_model(algo, ctx.config, train, ctx.artifacts_dir / "rl", ctx.progress)
        return RlPolicy(model)

    return factory


# --- artefacts -----------------------------------------------------------------------


def _adp_training_sets(config: Config, cycles: Sequence[str]) -> list[tuple[str, ...]]:
    # deferred: numba (dp)
    from ..dp.table import training_cycles

    return sorted({tuple(training_cycles(config, cycle)) for cycle in cycles})


def _adp_find(config: Config, models: Models, train: tuple[str, ...], artifacts: Path):
    # deferred: torch, onnxruntime (adp)
    from ..adp.artifact import adp_table_key, find_adp_model

    return find_adp_model(adp_table_key(config, models, train), config, artifacts / "adp")


def _adp_train(config: Config, models: Models, train: tuple[str, ...], artifacts: Path) -> Path:
    # deferred: torch, onnxruntime (adp)
    from ..adp.artifact import adp_model_path

    return adp_model_path(config, models, train, artifacts)


def _rl_training_sets(config: Config, cycles: Sequence[str]) -> list[tuple[str, ...]]:
    rl = config.rl
    return sorted({select_training_cycles(rl.train_cycles, rl.training, c) for c in cycles})


def _rl_artefact(algo: str) -> Artefact:
    def find(config: Config, models: Models, train: tuple[str, ...], artifacts: Path):
        # deferred: torch, SB3 (rl)
        from ..rl.artifact import find_rl_model

        return find_rl_model(algo, train, config, artifacts / "rl")

    def train(config: Config, models: Models, cycles: tuple[str, ...], artifacts: Path) -> Path:
        # deferred: torch, SB3 (rl)
        from ..rl.artifact import train_rl_model

        return train_rl_model(algo, config, cycles, artifacts / "rl")[0]

    return Artefact(_rl_training_sets, find, train, f"ecoacc rl train --algo {algo}")


# --- the registry --------------------------------------------------------------------

#: The front vehicle's own run: the reference row, not a follower (``simulate_front``).
FRONT = "front"
#: The full-preview bound: it reads the cycle ahead, unlike every deployable policy.
ORACLE = "oracle"

#: Every policy in the order of the paper's comparison (the report's rows).
REGISTRY: dict[str, PolicySpec] = {
    spec.name: spec
    for spec in (
        PolicySpec(
            FRONT,
            "front vehicle",
            PolicyKind.REFERENCE,
            "the front vehicle's own run on the cycle (the reference row)",
            None,
        ),
        PolicySpec(
            "idm",
            "IDM (conventional ACC)",
            PolicyKind.BASELINE,
            "Intelligent Driver Model: the conventional ACC baseline ([idm])",
            _idm,
        ),
        PolicySpec(
            "dp1",
            "DP-I",
            PolicyKind.TABLE_LOOKAHEAD,
            "DP-Forward I: one-step look-ahead on the DP value table ([dp])",
            _forward("dp1"),
            export=StepExport(
                "DP-Forward I: one-step look-ahead, expected cost-to-go under the front-speed "
                "chain",
                "{n} + {fine} candidate speeds, one lookup of the expected cost-to-go each",
                ExportTable.EXPECTED,
                steps_state_doc="steps since init (DP-I keeps no other state)",
            ),
        ),
        PolicySpec(
            "dp2",
            "DP-II",
            PolicyKind.TABLE_LOOKAHEAD,
            "DP-Forward II: two-step look-ahead, front speed extrapolated",
            _forward("dp2"),
            export=StepExport(
                "DP-Forward II: two-step look-ahead, front speed extrapolated linearly",
                "{n} x {n} + {fine} x {fine} candidate speed pairs, one table lookup each",
                predicts_front=True,
            ),
        ),
        PolicySpec(
            "adp",
            "ADP",
            PolicyKind.VALUE_NETWORK,
            "ADP-Forward: N-step look-ahead on the value network ([adp])",
            _adp,
            Artefact(_adp_training_sets, _adp_find, _adp_train, "ecoacc adp train"),
            export=StepExport(
                "ADP-Forward: N-step look-ahead with the value network as cost-to-go",
                predicts_front=True,
                network_description="ADP value network: cost-to-go J and feasibility logit at "
                "(gap, v, v_f)",
            ),
        ),
        PolicySpec(
            "dqn",
            "DQN",
            PolicyKind.POLICY_NETWORK,
            "DQN: Q-network over net-force levels, exported ONNX ([rl])",
            _rl("dqn"),
            _rl_artefact("dqn"),
            export=StepExport(
                "DQN policy: the greedy net force level, split optimally into (F_m, F_b)",
                network_description="DQN: greedy net wheel force level in N from the observation",
            ),
        ),
        PolicySpec(
            "ddpg",
            "DDPG",
            PolicyKind.POLICY_NETWORK,
            "DDPG: deterministic actor for (F_m, F_b), ONNX ([rl])",
            _rl("ddpg"),
            _rl_artefact("ddpg"),
            export=StepExport(
                "DDPG policy: the actor's (F_m, F_b), limited to the actuators",
                network_description="DDPG actor: (F_m, F_b) in N from the observation",
                network_outputs=2,
            ),
        ),
        PolicySpec(
            ORACLE,
            "oracle (whole cycle known)",
            PolicyKind.BOUND,
            "oracle DP: full preview of the front profile (the bound)",
            _oracle,
        ),
    )
}


def policy_names() -> list[str]:
    """Every policy name, the front reference first."""
    return list(REGISTRY)


def names_of(*kinds: PolicyKind) -> tuple[str, ...]:
    """The policies of these kinds, in the registry's order."""
    return tuple(name for name, spec in REGISTRY.items() if spec.kind in kinds)


def exported_specs(*kinds: PolicyKind) -> tuple[PolicySpec, ...]:
    """The policies of these kinds with a C step function, in the registry's order."""
    return tuple(spec for spec in REGISTRY.values() if spec.exported and spec.kind in kinds)


def learned_names() -> tuple[str, ...]:
    """The policies with a trained artefact."""
    return tuple(name for name, spec in REGISTRY.items() if spec.artefact is not None)


def exported_names() -> tuple[str, ...]:
    """The policies with a C step function."""
    return tuple(name for name, spec in REGISTRY.items() if spec.exported)


def policy_descriptions() -> dict[str, str]:
    return {name: spec.description for name, spec in REGISTRY.items()}


def check_policy_names(names: Sequence[str], allowed: Sequence[str] | None = None) -> None:
    """Reject unknown names before any work is done."""
    known = list(allowed) if allowed is not None else policy_names()
    for name in names:
        if name not in known:
            raise EcoAccError(f"unknown policy '{name}' (known: {', '.join(known)})")


def make_policy(
    name: str, context: PolicyContext, layer_constraints: ConstraintsConfig | None = None
) -> Policy:
    """Build the named follower policy, held to the profile's command layer
    (``layer_constraints`` in place of the config's: a car's delays told to the safety
    check, which no table or model depends on). The bound keeps the comfort limits but not
    the safety check, which guards against a front car it cannot foresee."""
    check_policy_names([name])
    build = REGISTRY[name].build
    if build is None:
        raise EcoAccError(f"'{name}' is the reference run, not a follower policy")
    config = context.config
    dt = config.simulation.time_step_s
    layer = config.constraints if layer_constraints is None else layer_constraints
    if REGISTRY[name].kind is PolicyKind.BOUND:
        layer = without_safety_check(layer)  # it knows the front car's future
    return with_comfort_limits(build(context), context.models, layer, dt)
