"""The policies: one registry that declares each, and their evaluation on drive cycles."""

from .evaluation import HEADLINE_KEYS, Evaluation, evaluate, result_row, trace_note
from .registry import (
    FRONT,
    ORACLE,
    REGISTRY,
    PolicyContext,
    PolicyKind,
    PolicySpec,
    check_policy_names,
    exported_names,
    learned_names,
    make_policy,
    names_of,
    policy_descriptions,
    policy_names,
)

__all__ = [
    "FRONT",
    "HEADLINE_KEYS",
    "ORACLE",
    "REGISTRY",
    "Evaluation",
    "PolicyContext",
    "PolicyKind",
    "PolicySpec",
    "check_policy_names",
    "evaluate",
    "exported_names",
    "learned_names",
    "make_policy",
    "names_of",
    "policy_descriptions",
    "policy_names",
    "result_row",
    "trace_note",
]
