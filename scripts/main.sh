#!/usr/bin/env bash
# The main job on the shipped defaults: set up, then `ecoacc pipeline` - fit, DP table (reused
# by its inputs hash), evaluate every policy, export the C into generated/, build it, measure
# its footprint, run it over vcan0 (HiL), and write results/report.md. Stages whose inputs did
# not change since the last run are reused, so a second run takes well under a minute.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$ROOT/scripts/setup.sh"
VENV=${ECOACC_VENV:-$ROOT/.venv}
cd "$ROOT"
"$VENV/bin/ecoacc" pipeline --out "${ECOACC_RESULTS:-results}" "$@"
