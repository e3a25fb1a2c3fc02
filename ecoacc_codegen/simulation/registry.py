"""Named policies for ``ecoacc evaluate``: each name maps to a factory.

A factory gets a :class:`PolicyContext` (models, config, the cycle to drive,
the protocol, where artefacts live). Stages with heavy dependencies (DP) are
imported only when their policy is built, so the CLI starts fast.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..config import Config
from ..cycles import DriveCycle
from ..errors import EcoAccError
from ..model import Models
from .policy import IdmPolicy, Policy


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

#: The front vehicle's own run: not a follower, evaluated by ``simulate_front``.
FRONT = "front"
#: The full-preview bound: it reads the cycle ahead, unlike every deployable policy.
ORACLE = "oracle"
_FACTORIES: dict[str, tuple[PolicyFactory, str]] = {}


def register_policy(name: str, factory: PolicyFactory, description: str) -> None:
    """Make ``name`` available to ``ecoacc evaluate --policy``."""
    _FACTORIES[name] = (factory, description)


def policy_names() -> list[str]:
    """Every policy name, the front reference first."""
    return [FRONT, *_FACTORIES]


def policy_descriptions() -> dict[str, str]:
    return {
        FRONT: "the front vehicle's own run on the cycle (the reference row)",
        **{name: desc for name, (_, desc) in _FACTORIES.items()},
    }


def check_policy_names(names: list[str]) -> None:
    """Reject unknown names before any work is done."""
    known = policy_names()
    for name in names:
        if name not in known:
            raise EcoAccError(f"unknown policy '{name}' (known: {', '.join(known)})")


def make_policy(name: str, context: PolicyContext) -> Policy:
    """Build the named follower policy."""
    check_policy_names([name])
    if name == FRONT:
        raise EcoAccError("'front' is the reference run, not a follower policy")
    return _FACTORIES[name][0](context)


def _idm(ctx: PolicyContext) -> Policy:
    return IdmPolicy(ctx.config.idm, ctx.models, ctx.config.simulation.time_step_s)


def _value_table(ctx: PolicyContext):  # the type lives in dp, imported lazily
    from ..dp.table import ensure_value_table, training_cycles

    train = training_cycles(ctx.config, ctx.cycle.name)
    return ensure_value_table(
        ctx.config, ctx.models, train, ctx.artifacts_dir / "dp", progress=ctx.progress
    )


def _dp1(ctx: PolicyContext) -> Policy:
    from ..dp.policies import DpForward1Policy

    return DpForward1Policy(_value_table(ctx), ctx.models, ctx.config)


def _dp2(ctx: PolicyContext) -> Policy:
    from ..dp.policies import DpForward2Policy

    return DpForward2Policy(_value_table(ctx), ctx.models, ctx.config)


def _oracle(ctx: PolicyContext) -> Policy:
    from ..dp.oracle import OraclePolicy, solve_oracle

    solution = solve_oracle(ctx.cycle, ctx.models, ctx.config, ctx.protocol, ctx.progress)
    return OraclePolicy(solution, ctx.models, ctx.config)


def _adp(ctx: PolicyContext) -> Policy:
    from ..adp.artifact import ensure_adp_model
    from ..adp.controller import AdpForwardPolicy
    from ..dp.table import training_cycles

    train = training_cycles(ctx.config, ctx.cycle.name)
    value_fn = ensure_adp_model(ctx.config, ctx.models, train, ctx.artifacts_dir, ctx.progress)
    return AdpForwardPolicy(value_fn, ctx.models, ctx.config)


def _rl(algo: str) -> PolicyFactory:
    def factory(ctx: PolicyContext) -> Policy:
        from ..cycles import select_training_cycles
        from ..rl.artifact import ensure_rl_model
        from ..rl.policy import RlPolicy

        rl = ctx.config.rl
        train = select_training_cycles(rl.train_cycles, rl.training, ctx.cycle.name)
        model = ensure_rl_model(algo, ctx.config, train, ctx.artifacts_dir / "rl", ctx.progress)
        return RlPolicy(model)

    return factory


register_policy("idm", _idm, "Intelligent Driver Model: the conventional ACC baseline ([idm])")
register_policy("dp1", _dp1, "DP-Forward I: one-step look-ahead on the DP value table ([dp])")
register_policy("dp2", _dp2, "DP-Forward II: two-step look-ahead, front speed extrapolated")
register_policy("adp", _adp, "ADP-Forward: N-step look-ahead on the value network ([adp])")
register_policy("dqn", _rl("dqn"), "DQN: Q-network over net-force levels, exported ONNX ([rl])")
register_policy("ddpg", _rl("ddpg"), "DDPG: deterministic actor for (F_m, F_b), ONNX ([rl])")
register_policy(ORACLE, _oracle, "oracle DP: full preview of the front profile (the bound)")
