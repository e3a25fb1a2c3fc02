#!/usr/bin/env bash
# Regenerate the committed C export (generated/) from the shipped artefacts, and the golden
# data the tests compare it with (tests/golden/). Commit both, with the reason, in one commit.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
.venv/bin/ecoacc-export --out generated --golden tests/golden "$@"
