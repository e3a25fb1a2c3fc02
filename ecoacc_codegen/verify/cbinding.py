"""The exported C, loaded into Python with ctypes: step functions and networks as callables.

Used by the property tests (any input, sequences of inputs) and by software-in-the-loop
runs of the exact code the target runs. The shared library is built once per content of
the export folder (gcc, ``-O2 -ffp-contract=off``, the export's own warning flags) and
cached by that content outside the folder (:func:`ecoacc_codegen.resources.build_cache_dir`).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import subprocess
from pathlib import Path

from ..errors import EcoAccError
from ..export.cflags import CFLAGS
from ..export.components import export_prefix, step_policies
from ..resources import build_cache_dir
from ..step_api import StepSignal, step_inputs, step_outputs

#: bytes reserved for a policy's state struct: the exported ones are 4 to 16 bytes (see
#: ecoacc-export --report), so this leaves room for any future one
STATE_BYTES = 256


#: the ctypes type of each C type of step_api.STEP_SIGNALS
CTYPES = {"double": ctypes.c_double, "uint8_t": ctypes.c_uint8, "uint32_t": ctypes.c_uint32}


def step_structure(name: str, signals: tuple[StepSignal, ...]) -> type[ctypes.Structure]:
    """A ctypes struct with the signals as fields, in order (ecoacc_input_t / _output_t)."""
    fields = [(s.name, CTYPES[s.c_type]) for s in signals]
    return type(name, (ctypes.Structure,), {"_fields_": fields})


CInput = step_structure("CInput", step_inputs())
COutput = step_structure("COutput", step_outputs())


def build_shared_library(generated: Path, cc: str = "gcc") -> Path:
    """``libecoacc.so`` of an export folder, rebuilt only when its sources change."""
    generated = Path(generated).resolve()
    sources = sorted(p for p in generated.glob("*.c") if p.name != "harness.c")
    if not sources:
        raise EcoAccError(f"{generated}: no exported C sources")
    digest = hashlib.sha256()
    for path in [*sources, *sorted(generated.glob("*.h"))]:
        digest.update(path.name.encode() + path.read_bytes())
    out_dir = build_cache_dir("ctypes")
    lib = out_dir / f"libecoacc-{digest.hexdigest()[:16]}.so"
    if not lib.is_file():
        tmp = lib.with_name(f"{lib.stem}.{os.getpid()}.tmp")  # builds may run side by side
        cmd = [cc, *CFLAGS, "-O2", "-fPIC", "-shared", "-o", str(tmp), *map(str, sources), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise EcoAccError(f"building {lib.name} failed: {done.stderr.strip()[:500]}")
        tmp.rename(lib)
    return lib


class ExportedC:
    """Every step function and network of one export folder."""

    def __init__(self, generated: Path, cc: str = "gcc") -> None:
        self.folder = Path(generated)
        self.manifest = json.loads((self.folder / "manifest.json").read_text())
        self.prefix = export_prefix(self.manifest)
        self.lib = ctypes.CDLL(str(build_shared_library(self.folder, cc)))
        for bound in ("min", "max"):
            function = self.function(f"motor_force_{bound}_N")
            function.restype, function.argtypes = ctypes.c_double, [ctypes.c_double]

    def function(self, name: str):
        """The exported C function ``<prefix>_<name>``."""
        return getattr(self.lib, f"{self.prefix}_{name}")

    @property
    def policies(self) -> list[str]:
        return sorted(step_policies(self.manifest))

    @property
    def networks(self) -> list[str]:
        return sorted(n[4:] for n in self.manifest["components"] if n.startswith("net_"))

    def step_function(self, policy: str) -> CStepFunction:
        if policy not in self.policies:
            raise EcoAccError(f"{self.folder}: no step function for '{policy}'")
        return CStepFunction(self.lib, policy, self.prefix)

    def network(self, name: str):
        """``f(x) -> (status, y)`` for ``ecoacc_net_<name>_infer``."""
        comp = self.manifest["components"][f"net_{name}"]
        n_in, n_out = int(comp["inputs"]), int(comp["outputs"])
        infer = self.function(f"net_{name}_infer")
        infer.restype = ctypes.c_int32

        def call(x) -> tuple[int, list[float]]:
            xin = (ctypes.c_float * n_in)(*x)
            yout = (ctypes.c_float * n_out)()
            return int(infer(xin, yout)), list(yout)

        return call


class CStepFunction:
    """One policy's ``init``/``step`` with a state buffer of its own (one instance)."""

    def __init__(self, lib: ctypes.CDLL, policy: str, prefix: str = "ecoacc") -> None:
        self.policy = policy
        self._init = getattr(lib, f"{prefix}_{policy}_init")
        self._step = getattr(lib, f"{prefix}_{policy}_step")
        self._state = ctypes.create_string_buffer(STATE_BYTES)
        self.reset()

    def reset(self) -> None:
        self._init(self._state)

    def set_state_bytes(self, raw: bytes) -> None:
        """Overwrite the state with arbitrary bytes (as a memory fault would)."""
        ctypes.memmove(self._state, raw[:STATE_BYTES], min(len(raw), STATE_BYTES))

    def step(
        self, gap_m: float, speed_mps: float, front_speed_mps: float, valid: int = 1
    ) -> tuple[float, float, int]:
        x = CInput(gap_m, speed_mps, front_speed_mps, valid)
        y = COutput()
        self._step(self._state, ctypes.byref(x), ctypes.byref(y))
        return y.motor_force_N, y.brake_force_N, int(y.status)
