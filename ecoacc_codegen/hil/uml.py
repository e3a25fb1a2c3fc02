"""A real ``vcan0`` where the kernel has no CAN: run a command inside user-mode Linux.

Debian's ``user-mode-linux`` is a Linux kernel that runs as an ordinary process and
ships the CAN modules; with ``rootfstype=hostfs`` the guest sees the host's file
system, so the same virtual environment and compiled ECU run inside it unchanged
(recipe: ../shared/reference/vcan-in-user-mode-linux.md). The guest's init script
loads can, can-raw, can-dev and vcan, brings ``vcan0`` up, runs the command in the
same working directory with the chosen environment variables, and writes the
command's exit status to a file on the shared file system (the exit status of
``linux`` itself says nothing about it), then powers off.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import EcoAccError

UML_BINARY = "linux"
MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "drivers/net/can/dev/can-dev.ko",  # vcan needs its symbols
    "drivers/net/can/vcan.ko",
)
#: environment passed into the guest (it starts with an empty one)
PASSED_ENV = ("PATH", "HOME", "LANG", "PYTHONPATH", "VIRTUAL_ENV", "TMPDIR")
HOW_TO_GET_VCAN = (
    "this kernel has no SocketCAN (socket(AF_CAN) fails). Either load it "
    "(sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up "
    "vcan0) or install user-mode Linux (sudo apt-get install user-mode-linux kmod) to run "
    "the HiL inside it (--uml auto)"
)


def kernel_has_can() -> bool:
    """Whether ``socket(AF_CAN, SOCK_RAW, CAN_RAW)`` works on this kernel."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def interface_exists(channel: str) -> bool:
    return Path(f"/sys/class/net/{channel}").exists()


def uml_available() -> bool:
    return shutil.which(UML_BINARY) is not None and Path("/usr/lib/uml/modules").is_dir()


def want_uml(mode: str, interface: str = "socketcan", channel: str = "vcan0") -> bool:
    """``--uml auto|always|never``: auto means only for SocketCAN on a ``vcan`` channel
    where the kernel has no CAN (every other python-can interface runs on the host)."""
    if interface != "socketcan":
        if mode == "always":
            raise EcoAccError(
                f"--uml always: user-mode Linux has a vcan channel only, not interface {interface}"
            )
        return False
    if mode == "auto" and not kernel_has_can() and not channel.startswith("vcan"):
        raise EcoAccError(
            f"this kernel has no SocketCAN, so there is no {channel}; user-mode Linux (--uml "
            "auto) gives a virtual vcan channel only"
        )
    if mode == "never":
        if not kernel_has_can():
            raise EcoAccError(HOW_TO_GET_VCAN)
        return False
    if mode == "always" or not kernel_has_can():
        if not uml_available():
            raise EcoAccError(HOW_TO_GET_VCAN)
        return True
    return False


# UML 6.1 restores its guests' FPU state with a 1 KiB PTRACE_SETREGSET that kernels on AMX
# hosts refuse (EFAULT: the guest's init dies); uml_xstate_shim.c, preloaded into `linux`,
# turns it into a full-size one (see the shim's comment).
SHIM_SOURCE = Path(__file__).with_name("uml_xstate_shim.c")


def xstate_shim() -> Path:
    """The shim as a shared library, built once per source version into the user's cache."""
    text = SHIM_SOURCE.read_bytes()
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ecoacc"
    lib = cache / f"uml_xstate_shim-{hashlib.sha256(text).hexdigest()[:12]}.so"
    if not lib.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = ["gcc", "-O2", "-shared", "-fPIC", "-o", str(tmp), str(SHIM_SOURCE), "-ldl"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise EcoAccError(f"building the UML xstate shim failed: {done.stderr.strip()}")
        tmp.rename(lib)
    return lib


@dataclass(frozen=True)
class UmlResult:
    returncode: int
    output: str  # the command's stdout and stderr


def run_in_uml(
    command: list[str],
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    memory: str = "2G",
    timeout_s: float = 1800.0,
    channel: str = "vcan0",
) -> UmlResult:
    """Boot user-mode Linux with ``channel`` up, run ``command`` in it, return its status."""
    if not uml_available():
        raise EcoAccError(HOW_TO_GET_VCAN)
    modules = _modules_dir()
    with tempfile.TemporaryDirectory(prefix="ecoacc-uml-", dir=_shared_tmp()) as tmp:
        tmp_dir = Path(tmp)
        status_file, log_file = tmp_dir / "status", tmp_dir / "output.log"
        init = tmp_dir / "init.sh"
        init.write_text(
            _init_script(
                command, cwd or Path.cwd(), env or {}, modules, channel, status_file, log_file
            )
        )
        init.chmod(0o755)
        boot = [
            UML_BINARY,
            f"mem={memory}",
            "rootfstype=hostfs",
            "rw",
            f"init={init}",
            "con=null",
            "con0=null,fd:1",
        ]
        try:
            # the console goes to a pipe: UML's console cannot use /dev/null (epoll refuses)
            kernel = subprocess.run(
                boot,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                errors="replace",
                timeout=timeout_s,
                check=False,
                env=_host_env(),
            )
        except subprocess.TimeoutExpired as exc:
            raise EcoAccError(f"user-mode Linux did not finish within {timeout_s:.0f} s") from exc
        output = log_file.read_text(errors="replace") if log_file.exists() else ""
        if not status_file.exists():
            console = "\n".join(kernel.stdout.splitlines()[-15:])
            raise EcoAccError(
                f"user-mode Linux ended without the command's status; its console:\n{console}"
            )
        return UmlResult(int(status_file.read_text().strip() or "1"), output)


def _host_env() -> dict[str, str]:
    env = dict(os.environ)
    if os.uname().machine == "x86_64":
        env["LD_PRELOAD"] = str(xstate_shim())
    return env


def _modules_dir() -> Path:
    versions = sorted(Path("/usr/lib/uml/modules").iterdir())
    if not versions:
        raise EcoAccError("user-mode-linux is installed without its modules")
    return versions[-1] / "kernel"


def _shared_tmp() -> str:
    """A host folder the guest sees at the same path (hostfs shares the whole tree)."""
    return os.environ.get("TMPDIR", "/tmp")


def _init_script(command, cwd, env, modules, channel, status_file, log_file) -> str:
    exports = {k: os.environ[k] for k in PASSED_ENV if k in os.environ}
    exports.update(env)
    lines = [
        "#!/bin/sh",
        "# PID 1 of the user-mode Linux guest (written by ecoacc_codegen.hil.uml)",
        "mount -t proc proc /proc",
        "mount -t sysfs sys /sys",
        "mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm  # python multiprocessing",
    ]
    lines += [f"insmod {modules / m}" for m in MODULES]
    lines += [
        f"ip link add dev {channel} type vcan",
        f"ip link set up {channel}",
        *(f"export {k}={shlex.quote(v)}" for k, v in sorted(exports.items())),
        f"cd {shlex.quote(str(cwd))}",
        f"{shlex.join(command)} > {shlex.quote(str(log_file))} 2>&1",
        f"echo $? > {shlex.quote(str(status_file))}",
        "sync",
        "poweroff -f",
    ]
    return "\n".join(lines) + "\n"
