"""ecoacc-codegen: Eco-ACC controllers from optimal control and learning to embedded C."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ecoacc-codegen")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+source"
