#!/usr/bin/env bash
# The main job on the shipped defaults: set up, then run the whole pipeline into results/.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$ROOT/scripts/setup.sh"
VENV=${ECOACC_VENV:-$ROOT/.venv}
cd "$ROOT"
exec "$VENV/bin/ecoacc" pipeline --out "${ECOACC_RESULTS:-results}" "$@"
