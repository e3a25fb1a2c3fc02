"""Where the toolkit's own files are: templates, the CAN database, package data.

In a source checkout ``templates/`` and ``hil/`` at the top level are the single sources;
an installed wheel carries them inside the package (see ``pyproject.toml``).
"""

from __future__ import annotations

import os
import tempfile
from importlib import resources
from pathlib import Path

from .errors import EcoAccError

_PACKAGE = Path(__file__).resolve().parent
_CHECKOUT = _PACKAGE.parent


def in_checkout() -> bool:
    """Whether this package runs from a source checkout (not an installed wheel)."""
    return (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "templates").is_dir()


def package_dir() -> Path:
    """The installed (or checked-out) ``ecoacc_codegen`` package folder."""
    return _PACKAGE


def templates_dir() -> Path:
    """The jinja2 templates of the C export."""
    if in_checkout():
        return _CHECKOUT / "templates"
    return _required(Path(str(resources.files("ecoacc_codegen") / "templates")), "templates")


def shipped_adp_models_dir() -> Path:
    """The ADP value networks shipped in the package (``data/models``)."""
    return Path(str(resources.files("ecoacc_codegen") / "data" / "models"))


def shipped_rl_models_dir() -> Path:
    """The DQN and DDPG policies shipped in the package (``data/models/rl``)."""
    return shipped_adp_models_dir() / "rl"


def dbc_path() -> Path:
    """``ecoacc.dbc``: the CAN layout of the HiL link."""
    if in_checkout():
        return _CHECKOUT / "hil" / "ecoacc.dbc"
    dbc = Path(str(resources.files("ecoacc_codegen") / "dbc" / "ecoacc.dbc"))
    return _required(dbc, "the CAN database")


def build_cache_dir(kind: str) -> Path:
    """Where builds of an export are cached (never inside the export folder):
    ``$ECOACC_CACHE`` or the system's temporary folder, one subfolder per kind."""
    root = Path(os.environ.get("ECOACC_CACHE", tempfile.gettempdir()))
    folder = root / f"ecoacc-{kind}-{os.getuid()}"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _required(path: Path, what: str) -> Path:
    if not path.exists():
        raise EcoAccError(
            f"{path}: {what} missing from this installation (reinstall ecoacc-codegen)"
        )
    return path


def data_dir() -> Path:
    """Package data: cycles, motor maps, example vehicles, shipped models."""
    return _PACKAGE / "data"
