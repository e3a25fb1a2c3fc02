"""ecoacc-codegen: Eco-ACC controllers from optimal control and learning to embedded C."""

#: The one source of the version (pyproject.toml reads it; CHANGELOG.md describes it).
__version__ = "0.3.0"
