"""Co-simulation FMUs (FMI 3.0 and FMI 2.0) of the step functions in an export folder.

A post-export step: it reads only the folder's files (``manifest.json``, the C sources and
headers), so it does not depend on how the exporter works. For each policy P it writes

- ``<prefix>_P.fmu``: FMI 3.0, model identifier ``<prefix>_P``,
  binary ``binaries/x86_64-linux/<prefix>_P.so``, ``sources/buildDescription.xml``;
- ``<prefix>_P_fmi2.fmu``: FMI 2.0, model identifier ``<prefix>_P_fmi2``,
  binary ``binaries/linux64/<prefix>_P_fmi2.so``, source files listed in the model description.

Each holds ``modelDescription.xml``, ``sources/`` (the wrapper ``<prefix>_P_fmi3.c`` or
``<prefix>_P_fmi2.c`` and the export's sources that P needs: the closure of its
``#include "..."`` lines, each header with its ``.c``) and the binary, which gcc compiles with
the export's flags (cflags.CFLAGS: the warning rules as errors, ``-ffp-contract=off``) and
``-O2 -fPIC -shared -fvisibility=hidden`` (only the FMI functions are exported, so several
FMUs in one process do not interpose each other's ``<prefix>_*`` symbols). The FMI headers
come from the installed fmpy package at build time; they are not shipped in the FMU.

Output is deterministic: zip entries sorted, fixed timestamps and permissions, no absolute
paths, the instantiation token a hash of the inputs. gcc compiles in a temporary folder from
relative paths without debug information, so on one machine with one gcc the binary is
reproducible too (tests/test_fmu.py checks that two builds give byte-identical FMUs).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import shutil
import subprocess
import tempfile
import time
import uuid
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from xml.sax.saxutils import escape

from .. import __version__, step_api
from ..errors import EcoAccError
from .cflags import CFLAGS
from .components import step_policies
from .plan import render_planned
from .prefix import DEFAULT_PREFIX
from .render import banner, environment

_log = logging.getLogger(__name__)

FMI_VERSIONS = ("3.0", "2.0")
#: gcc flags of the FMU binary, before the sources (the export's warning rules and -O2)
BINARY_CFLAGS = (*CFLAGS, "-O2", "-fPIC", "-shared", "-fvisibility=hidden")
#: after the sources: every symbol resolved inside the FMU or by libm/libc
BINARY_LDFLAGS = ("-Wl,--no-undefined", "-lm")
#: build options an importer compiling the sources must keep for the same results
SOURCE_COMPILER_OPTIONS = "-std=c99 -O2 -ffp-contract=off"
#: status bit the wrapper adds when it refuses a doStep (bit 15: clear of the step API's bits)
STEP_REFUSED_BIT = 0x8000
STEP_REFUSED_TEXT = "the FMU refused the doStep (wrong step size or call order): fallback command"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


@dataclass(frozen=True)
class FmiTarget:
    """What differs between the FMI versions."""

    version: str
    suffix: str  # of the model identifier and the .fmu file
    platform: str  # folder under binaries/
    wrapper_template: str
    description_template: str


TARGETS = {
    "3.0": FmiTarget(
        "3.0", "", "x86_64-linux", "fmu_fmi3.c.j2", "fmu_model_description_fmi3.xml.j2"
    ),
    "2.0": FmiTarget(
        "2.0", "_fmi2", "linux64", "fmu_fmi2.c.j2", "fmu_model_description_fmi2.xml.j2"
    ),
}


@dataclass(frozen=True)
class FmuVariable:
    """One scalar of the FMU interface (the value references are also the FMI 2.0 indices)."""

    name: str
    vr: int
    macro: str  # {PREFIX}_FMU_VR_<macro> in the wrapper
    causality: str
    kind: str  # real, boolean or status
    unit: str | None
    description: str
    start: float | bool | int

    @property
    def variability(self) -> str:
        return "continuous" if self.kind == "real" and self.causality == "input" else "discrete"

    @property
    def initial(self) -> str | None:
        return "exact" if self.causality == "output" else None

    @property
    def start_xml(self) -> str:
        if isinstance(self.start, bool):
            return "true" if self.start else "false"
        return repr(self.start)


#: the FMU kind of each C type of step_api.STEP_SIGNALS
FMU_KINDS = {"double": "real", "uint8_t": "boolean", "uint32_t": "status"}
#: FMU descriptions that differ from the C field's comment (the status one is built from
#: the export's status bits)
FMU_DESCRIPTIONS = {
    "speed_mps": "host speed",
    "front_speed_mps": "front speed",
    "valid": "true: the measurements are fresh and trusted; false gives the fallback command",
    "motor_force_N": "motor wheel force (< 0: regeneration), held from one doStep to the next",
    "brake_force_N": "friction brake force (>= 0), held from one doStep to the next",
    "status": "status bits",
}


def step_variables() -> tuple[FmuVariable, ...]:
    """The FMU's variables: the fields of ecoacc_input_t / ecoacc_output_t
    (step_api.STEP_SIGNALS), value references 1, 2, ... in their order. Before the first
    doStep the inputs are invalid (valid = false: the fallback) and the outputs hold no
    command (0 N)."""
    return tuple(_variable(vr, s) for vr, s in enumerate(step_api.STEP_SIGNALS, start=1))


def _variable(vr: int, signal: step_api.StepSignal) -> FmuVariable:
    kind = FMU_KINDS[signal.c_type]
    start = {"real": 0.0, "boolean": False, "status": 0}[kind]
    # the C comment without its unit and range: "distance to the front vehicle, m (> 0)"
    description = FMU_DESCRIPTIONS.get(signal.name, signal.doc.split(",")[0])
    macro = (signal.name.rsplit("_", 1)[0] if signal.unit else signal.name).upper()
    return FmuVariable(
        signal.name, vr, macro, signal.direction, kind, signal.unit, description, start
    )


VARIABLES = step_variables()
UNITS = (
    ("m", (("m", 1),)),
    ("m/s", (("m", 1), ("s", -1))),
    ("N", (("kg", 1), ("m", 1), ("s", -2))),
    ("s", (("s", 1),)),
)
LOG_CATEGORIES = (
    ("logStatusError", "errors: refused calls, always logged"),
    ("logStatusWarning", "a step whose command is a fallback (on by default)"),
    ("logEvents", "every change of the status word (debug logging)"),
)


@dataclass(frozen=True)
class ExportFolder:
    """What the FMUs take from an export folder."""

    path: Path
    prefix: str
    policies: tuple[str, ...]
    time_step_s: float
    status_bits: tuple[tuple[int, str], ...]  # (bit, meaning), the wrapper's bit included


def fmi_headers_dir() -> Path:
    """The FMI 2.0 and 3.0 headers that the installed fmpy ships (``fmpy/c-code``)."""
    try:
        folder = Path(str(resources.files("fmpy") / "c-code"))
    except ModuleNotFoundError:
        raise EcoAccError("FMU build: fmpy is not installed (pip install fmpy)") from None
    if not (folder / "fmi3Functions.h").is_file() or not (folder / "fmi2Functions.h").is_file():
        raise EcoAccError(f"FMU build: no FMI headers in {folder}")
    return folder


def build_fmus(
    generated: Path,
    out_dir: Path,
    fmi_versions: Sequence[str] = FMI_VERSIONS,
    prefix: str = DEFAULT_PREFIX,
    policies: Iterable[str] | None = None,
    progress: Callable[[str], None] | None = None,
    cc: str = "gcc",
) -> list[Path]:
    """Writes one co-simulation FMU per policy and FMI version into ``out_dir``; their paths."""
    progress = progress or _log.info
    export = read_export(Path(generated), prefix)
    chosen = _chosen_policies(export, policies)
    targets = [_target(v) for v in fmi_versions]
    headers = fmi_headers_dir()
    if shutil.which(cc) is None:
        raise EcoAccError(f"FMU build: {cc} not found")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for policy in chosen:
        for target in targets:
            start_s = time.perf_counter()
            path = build_fmu(export, policy, target, out_dir, headers, cc)
            elapsed_s = time.perf_counter() - start_s
            progress(f"{path.name}: {path.stat().st_size:,} bytes, built in {elapsed_s:.1f} s")
            paths.append(path)
    return paths


def read_export(generated: Path, prefix: str = DEFAULT_PREFIX) -> ExportFolder:
    """The policies, control period and status bits of an export folder."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", prefix):
        raise EcoAccError(f"FMU build: prefix '{prefix}' is not a lower-case C identifier")
    manifest_path = generated / "manifest.json"
    if not manifest_path.is_file():
        raise EcoAccError(f"FMU build: {manifest_path} not found (not an export folder)")
    manifest = json.loads(manifest_path.read_text())
    return ExportFolder(
        generated,
        prefix,
        tuple(step_policies(manifest)),
        _time_step_s(generated, prefix),
        _status_bits(generated, prefix),
    )


def build_fmu(
    export: ExportFolder, policy: str, target: FmiTarget, out_dir: Path, headers: Path, cc: str
) -> Path:
    """One FMU: render the wrapper and descriptions, compile, zip (replacing any old file)."""
    identifier = f"{export.prefix}_{policy}{target.suffix}"
    wrapper = f"{export.prefix}_{policy}_fmi{target.version[0]}.c"
    sources = {name: (export.path / name).read_bytes() for name in policy_sources(export, policy)}
    token = _token(target, identifier, sources)
    compilation_units = [wrapper, *(name for name in sources if name.endswith(".c"))]
    context = _context(export, policy, identifier, wrapper, token, compilation_units)
    env = environment(export.prefix)
    sources[wrapper] = render_planned(env, target.wrapper_template, context).text.encode()
    entries = {f"sources/{name}": data for name, data in sources.items()}
    description = render_planned(env, target.description_template, context)
    entries["modelDescription.xml"] = description.text.encode()
    if target.version == "3.0":
        build_xml = render_planned(env, "fmu_build_description.xml.j2", context)
        entries["sources/buildDescription.xml"] = build_xml.text.encode()
    binary = f"binaries/{target.platform}/{identifier}.so"
    entries[binary] = compile_binary(sources, binary, headers, cc)
    path = out_dir / f"{identifier}.fmu"
    _write_zip(path, entries, executable={binary})
    return path


def policy_sources(export: ExportFolder, policy: str) -> list[str]:
    """File names of the export that ``policy``'s FMU compiles: the closure of its includes."""
    p = export.prefix
    todo = [f"{p}_{policy}.c", f"{p}_{policy}.h", f"{p}_model.h", f"{p}_types.h"]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = export.path / name
        if "/" in name or "\\" in name or not path.is_file():
            raise EcoAccError(f"FMU build: {export.path}: '{name}' is not a file of the export")
        seen.add(name)
        todo += _INCLUDE.findall(path.read_text())
        if name.endswith(".h") and (export.path / f"{name[:-2]}.c").is_file():
            todo.append(f"{name[:-2]}.c")
    return sorted(seen)


def compile_binary(sources: dict[str, bytes], binary: str, headers: Path, cc: str) -> bytes:
    """The shared library of the sources, built from relative paths in a temporary folder."""
    with tempfile.TemporaryDirectory(prefix="ecoacc-fmu-") as tmp:
        build = Path(tmp)
        for name, data in sources.items():
            (build / "sources" / name).parent.mkdir(parents=True, exist_ok=True)
            (build / "sources" / name).write_bytes(data)
        (build / binary).parent.mkdir(parents=True)
        c_files = [f"sources/{name}" for name in sorted(sources) if name.endswith(".c")]
        cmd = [cc, *BINARY_CFLAGS, f"-I{headers}", "-o", binary, *c_files, *BINARY_LDFLAGS]
        done = subprocess.run(cmd, cwd=build, capture_output=True, text=True)
        if done.returncode != 0:
            raise EcoAccError(f"FMU build: {cc} failed for {binary}: {done.stderr.strip()[:800]}")
        return (build / binary).read_bytes()


def _context(
    export: ExportFolder,
    policy: str,
    identifier: str,
    wrapper: str,
    token: str,
    compilation_units: list[str],
) -> dict:
    status_texts = [(f"0x{bit:X}u", _c_text(text)) for bit, text in export.status_bits]
    bits_text = "; ".join(f"0x{bit:X}: {text}" for bit, text in export.status_bits)
    status_description = f"{export.prefix.upper()}_STATUS_* bits of the last step ({bits_text})"
    variables = [
        replace(v, description=_xml(status_description if v.kind == "status" else v.description))
        for v in step_variables()
    ]
    return {
        "banner": banner(f"the {export.prefix}_{policy} step function (FMU wrapper)"),
        "prefix": export.prefix,
        "PREFIX": export.prefix.upper(),
        "policy": policy,
        "model_identifier": identifier,
        "wrapper_name": wrapper,
        "token": token,
        "description": _xml(_policy_description(export, policy, identifier)),
        "generation_tool": _xml(f"ecoacc-export {__version__}"),
        "step_size_s": repr(export.time_step_s),
        "step_refused_bit": f"0x{STEP_REFUSED_BIT:X}u",
        "status_texts": status_texts,
        "start": {v.name: _c_start(v) for v in variables if v.causality == "input"},
        "variables": variables,
        "units": [{"name": _xml(name), "base": base} for name, base in UNITS],
        "log_categories": [(name, _xml(text)) for name, text in LOG_CATEGORIES],
        "sources": compilation_units,
        "compiler_options": SOURCE_COMPILER_OPTIONS,
    }


def _policy_description(export: ExportFolder, policy: str, identifier: str) -> str:
    header = (export.path / f"{export.prefix}_{policy}.h").read_text()
    found = re.search(rf"\*\s*{export.prefix}_{policy}\.h - (.+)", header)
    what = found.group(1).strip() if found else f"the {policy} controller"
    return (
        f"Eco-ACC controller {policy} ({what}) as a co-simulation FMU ({identifier}): "
        f"one controller step per doStep of {export.time_step_s!r} s"
    )


def _time_step_s(generated: Path, prefix: str) -> float:
    """The control period of the export (the ``<PREFIX>_TIME_STEP_S`` macro of the model)."""
    header = generated / f"{prefix}_model.h"
    macro = f"{prefix.upper()}_TIME_STEP_S"
    found = header.is_file() and re.search(rf"#define\s+{macro}\s+(\S+)", header.read_text())
    if not found:
        raise EcoAccError(f"FMU build: {header} does not define {macro}")
    try:
        step_s = float(found.group(1))
    except ValueError:
        step_s = math.nan
    if not (math.isfinite(step_s) and step_s > 0.0):
        raise EcoAccError(f"FMU build: {macro} = {found.group(1)} is not a positive period")
    return step_s


def _status_bits(generated: Path, prefix: str) -> tuple[tuple[int, str], ...]:
    """The step API's status bits with their comments, and the wrapper's own bit."""
    header = generated / f"{prefix}_types.h"
    if not header.is_file():
        raise EcoAccError(f"FMU build: {header} not found")
    pattern = rf"#define\s+{prefix.upper()}_STATUS_\w+\s+(0x[0-9A-Fa-f]+)u?\s*/\*\s*(.*?)\s*\*/"
    bits = [(int(value, 16), text) for value, text in re.findall(pattern, header.read_text())]
    bits = [(bit, text) for bit, text in bits if bit != 0]
    if any(bit & STEP_REFUSED_BIT for bit, _ in bits):
        raise EcoAccError(f"FMU build: status bit 0x{STEP_REFUSED_BIT:X} is taken in {header}")
    return (*bits, (STEP_REFUSED_BIT, STEP_REFUSED_TEXT))


def _chosen_policies(export: ExportFolder, policies: Iterable[str] | None) -> list[str]:
    if policies is None:
        chosen = list(export.policies)
    else:
        chosen = list(dict.fromkeys(policies))
        missing = [p for p in chosen if p not in export.policies]
        if missing:
            raise EcoAccError(
                f"FMU build: {export.path} has no step function for {', '.join(missing)} "
                f"(it has {', '.join(export.policies) or 'none'})"
            )
    if not chosen:
        raise EcoAccError(f"FMU build: {export.path} has no step functions")
    return chosen


def _target(version: str) -> FmiTarget:
    if version not in TARGETS:
        raise EcoAccError(f"FMU build: FMI version '{version}' (known: {', '.join(TARGETS)})")
    return TARGETS[version]


def _token(target: FmiTarget, identifier: str, sources: dict[str, bytes]) -> str:
    """A UUID-formatted hash of what defines the FMU: version, identifier, sources, templates."""
    digest = hashlib.sha256(f"{target.version}\0{identifier}\0".encode())
    for name in sorted(sources):
        digest.update(name.encode() + b"\0" + sources[name] + b"\0")
    env = environment()
    for template in _templates(target):
        text, _, _ = env.loader.get_source(env, template)
        digest.update(text.encode())
    return "{" + str(uuid.UUID(bytes=digest.digest()[:16])) + "}"


def _templates(target: FmiTarget) -> list[str]:
    names = [target.wrapper_template, target.description_template, "fmu_core.c.j2"]
    return names + (["fmu_build_description.xml.j2"] if target.version == "3.0" else [])


def _write_zip(path: Path, entries: dict[str, bytes], executable: set[str]) -> None:
    """A zip with sorted entries, fixed dates and permissions; replaces ``path`` at the end."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w") as zf:
            for name in sorted(entries):
                info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.create_system = 3  # Unix, so the permissions below hold
                info.external_attr = (0o755 if name in executable else 0o644) << 16
                zf.writestr(info, entries[name], compresslevel=9)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _c_start(v: FmuVariable) -> str:
    """An input's start value as C (a double, or 0u / 1u)."""
    return repr(float(v.start)) if v.kind == "real" else ("1u" if v.start else "0u")


def _xml(text: str) -> str:
    """Text for an XML attribute value."""
    return escape(text, {'"': "&quot;"})


def _c_text(text: str) -> str:
    """Text for a C string literal (printable ASCII without quotes or backslashes)."""
    return "".join(c if c.isascii() and c.isprintable() and c not in '"\\' else "?" for c in text)
