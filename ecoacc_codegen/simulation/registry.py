"""Named policies for ``ecoacc evaluate``: each name maps to a factory.

Later stages (DP, ADP, RL) add their policies with :func:`register_policy`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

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
    cycle: DriveCycle  # the cycle to be driven (only for a protocol that trains on it)


PolicyFactory = Callable[[PolicyContext], Policy]

#: The front vehicle's own run: not a follower, evaluated by ``simulate_front``.
FRONT = "front"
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


def make_policy(name: str, context: PolicyContext) -> Policy:
    """Build the named follower policy."""
    if name not in _FACTORIES:
        known = ", ".join(policy_names())
        raise EcoAccError(f"unknown policy '{name}' (known: {known})")
    return _FACTORIES[name][0](context)


register_policy(
    "idm",
    lambda ctx: IdmPolicy(ctx.config.idm, ctx.models, ctx.config.simulation.time_step_s),
    "Intelligent Driver Model: the conventional ACC baseline ([idm] in the config)",
)
