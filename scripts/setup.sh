#!/usr/bin/env bash
# Set up what ecoacc needs on a fresh Debian/Ubuntu machine; safe to run again (a no-op then).
#   - system packages via apt-get, only where missing (python3 with venv, gcc, clang, make,
#     the PowerPC cross compiler and qemu-user, clang's fuzzer runtime, cppcheck, valgrind,
#     user-mode-linux, kmod and can-utils for the HiL over vcan0)
#   - a virtual environment (.venv, or $ECOACC_VENV) with the pinned requirements
#     (requirements.lock; torch is the CPU build, pinned) and this package installed
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${ECOACC_VENV:-$ROOT/.venv}

log() { printf '[setup] %s\n' "$*" >&2; }

apt_install() {
    local sudo=""
    [ "$(id -u)" -eq 0 ] || sudo=sudo
    log "installing system packages: $*"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@"
}

system_packages() {
    local missing=()
    command -v python3 >/dev/null || missing+=(python3)
    python3 -c 'import venv, ensurepip' 2>/dev/null || missing+=(python3-venv python3-pip)
    command -v gcc >/dev/null || missing+=(gcc libc6-dev)
    # the exported C is built with gcc and clang, and for the big-endian PowerPC target
    # (MicroAutoBox II class), whose golden outputs are checked under qemu-ppc
    command -v clang >/dev/null || missing+=(clang)
    command -v powerpc-linux-gnu-gcc >/dev/null || missing+=(gcc-powerpc-linux-gnu libc6-dev-powerpc-cross)
    command -v qemu-ppc >/dev/null || missing+=(qemu-user)
    command -v make >/dev/null || missing+=(make)
    # C integration: the export's CMake package and a C++ caller of its headers
    command -v cmake >/dev/null || missing+=(cmake)
    command -v g++ >/dev/null || missing+=(g++)
    # proving the exported C: libFuzzer + sanitizers (clang's runtime), cppcheck with its MISRA
    # addon, valgrind's callgrind for instruction counts
    if ! command -v clang >/dev/null \
        || [ ! -f "$(clang -print-resource-dir)/lib/linux/libclang_rt.fuzzer-x86_64.a" ]; then
        missing+=(libclang-rt-dev)
    fi
    command -v cppcheck >/dev/null || missing+=(cppcheck)
    command -v valgrind >/dev/null || missing+=(valgrind)
    # HiL over a real vcan0: user-mode Linux (with its CAN modules) where the kernel has no
    # SocketCAN, kmod for insmod inside it, can-utils for the candump interoperability check
    command -v linux >/dev/null || missing+=(user-mode-linux)
    command -v insmod >/dev/null || missing+=(kmod)
    command -v candump >/dev/null || missing+=(can-utils)
    if [ ${#missing[@]} -gt 0 ]; then apt_install "${missing[@]}"; fi
    python3 - <<'PY' || { log "Python >= 3.11 is required"; exit 1; }
import sys
sys.exit(0 if sys.version_info >= (3, 11) else 1)
PY
}

# pip, minus the "Location ... is ignored" noise some machines' pip config causes
pip_quiet() {
    "$VENV/bin/python" -m pip -q --disable-pip-version-check "$@" 2>&1 \
        | { grep -v '^WARNING: Location .* is ignored' || true; } >&2
}

python_env() {
    local stamp
    stamp=$(cat "$ROOT/requirements.lock" "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1)
    if [ ! -x "$VENV/bin/python" ]; then
        log "creating the virtual environment $VENV"
        python3 -m venv "$VENV"
    fi
    if [ "$(cat "$VENV/.ecoacc-stamp" 2>/dev/null)" != "$stamp" ]; then
        log "installing the pinned Python packages (a minute or two the first time)"
        pip_quiet install -r "$ROOT/requirements.lock"
        pip_quiet install --no-deps -e "$ROOT"
        echo "$stamp" >"$VENV/.ecoacc-stamp"
    fi
}

system_packages
python_env
log "ready: $VENV"
