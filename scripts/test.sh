#!/usr/bin/env bash
# The whole test suite: set up, lint (ruff), the layer contract (import-linter), then every
# test (slow ones included).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$ROOT/scripts/setup.sh"
VENV=${ECOACC_VENV:-$ROOT/.venv}
cd "$ROOT"
"$VENV/bin/ruff" check ecoacc_codegen tests benchmarks
"$VENV/bin/ruff" format --check -q ecoacc_codegen tests benchmarks
"$VENV/bin/lint-imports" --no-cache
# one worker per core (at most 4), each test file in one worker (module fixtures run once)
exec "$VENV/bin/python" -m pytest -n auto --maxprocesses 4 --dist loadfile "$@"
