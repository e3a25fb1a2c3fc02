"""HiL runs of several policies and cycles in one go (one user-mode Linux boot where needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import EcoAccError
from .uml import interface_exists, kernel_has_can, want_uml


def hil_unavailable(channel: str) -> str | None:
    """Why no HiL run is possible here (None: it is, natively or in user-mode Linux)."""
    try:
        in_uml = want_uml("auto")
    except EcoAccError as exc:
        return str(exc).splitlines()[0]
    if not in_uml and kernel_has_can() and not interface_exists(channel):
        return f"no {channel} interface (ip link add dev {channel} type vcan)"
    return None


def run_hil_batch(
    policies: list[str],
    cycles: list[str],
    generated: Path,
    out_dir: Path,
    config_path: str | None = None,
) -> dict[str, Any]:
    """``ecoacc hil`` for every policy x cycle; one ``hil-<policy>-<cycle>.json`` each."""
    from ..cli.main import main

    argv = ["hil", "--policy", ",".join(policies), "--cycle", ",".join(cycles)]
    argv += ["--generated", str(generated), "--out", str(out_dir)]
    if config_path:
        argv += ["--config", config_path]
    for stale in Path(out_dir).glob("hil-*.json"):
        stale.unlink()
    if main(argv) != 0:
        raise EcoAccError("the HiL runs failed (see above)")
    missing = [
        f"{p}/{c}"
        for p in policies
        for c in cycles
        if not (out_dir / f"hil-{p}-{c}.json").is_file()
    ]
    if missing:
        raise EcoAccError(f"HiL: no result for {', '.join(missing)}")
    return {"runs": [f"hil-{p}-{c}.json" for p in policies for c in cycles]}
