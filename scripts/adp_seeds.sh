#!/usr/bin/env bash
# ADP over seeds: is a retrained network a lottery?
#   bash scripts/adp_seeds.sh [FIRST_SEED] [LAST_SEED]        (default 1 5)
# Fits one network per seed at the shipped width ([adp] seeds = 1, seed = N: each is the
# candidate of that seed that `ecoacc adp train` ranks), into artifacts/adp
# (ECOACC_ARTIFACTS), and drives it and DP-II on the evaluation, validation and check cycles
# under both protocols (`ecoacc evaluate --json`, JSON in results/adp-seeds/,
# ECOACC_ADP_SEEDS_OUT). Prints per seed the smallest margin over DP-II on the evaluation
# cycles and whether it is DP-II's equal on every one of them, the validation score that
# ranks it, and its figures on the check cycles; the same goes to summary.md there.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
FIRST=${1:-1}
LAST=${2:-5}
CYCLES=hwfet,us06,wltc3b,udds,nedc,stopgo,tsdc42648
OUT=${ECOACC_ADP_SEEDS_OUT:-$ROOT/results/adp-seeds}
ARTIFACTS=${ECOACC_ARTIFACTS:-$ROOT/artifacts}
ECOACC=${ECOACC:-$ROOT/.venv/bin/ecoacc}
PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
mkdir -p "$OUT"
for seed in $(seq "$FIRST" "$LAST"); do
    printf '[adp]\nseed = %d\nseeds = 1\n' "$seed" >"$OUT/seed-$seed.toml"
    echo "seed $seed: ecoacc evaluate --policy adp (trains the network if missing)" >&2
    (cd "$ROOT" && "$ECOACC" evaluate -q --config "$OUT/seed-$seed.toml" --policy adp \
        --cycle "$CYCLES" --protocol both --no-oracle --json --artifacts "$ARTIFACTS") \
        >"$OUT/seed-$seed.json"
done
(cd "$ROOT" && "$ECOACC" evaluate -q --policy dp2 --cycle "$CYCLES" --protocol both \
    --no-oracle --json --artifacts "$ARTIFACTS") >"$OUT/dp2.json"
"$PYTHON" - "$OUT" "$FIRST" "$LAST" <<'PY'
import json
import sys
from pathlib import Path

from ecoacc_codegen.cycles import CHECK_CYCLES, EVALUATION_CYCLES, VALIDATION_CYCLES

out, first, last = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])


def ratios(path):
    rows = json.loads(path.read_text())
    return {(r["cycle"], r["protocol"]): r for r in rows}


dp2 = ratios(out / "dp2.json")
lines = [
    "| seed | smallest margin over DP-II, evaluation cycles (points) | DP-II's equal on all six "
    "| validation score (trip, udds / nedc, %) | stopgo / tsdc42648, trip (%) | gap beyond the "
    "window (steps) |",
    "| ---: | ---: | --- | --- | --- | ---: |",
]
equal = 0
for seed in range(first, last + 1):
    adp = ratios(out / f"seed-{seed}.json")
    margins = [
        adp[c, p]["ratio_vs_front_pct"] - dp2[c, p]["ratio_vs_front_pct"]
        for c in EVALUATION_CYCLES
        for p in ("paper", "trip")
    ]
    held = min(margins) >= 0.0
    equal += held
    valid = " / ".join(f"{adp[c, 'trip']['ratio_vs_front_pct']:.1f}" for c in VALIDATION_CYCLES)
    check = " / ".join(f"{adp[c, 'trip']['ratio_vs_front_pct']:.1f}" for c in CHECK_CYCLES)
    beyond = sum(r["gap_violations"] for r in adp.values())
    lines.append(
        f"| {seed} | {min(margins):+.2f} | {'yes' if held else 'no'} | {valid} | {check} | "
        f"{beyond} |"
    )
dp2_valid = " / ".join(f"{dp2[c, 'trip']['ratio_vs_front_pct']:.1f}" for c in VALIDATION_CYCLES)
dp2_check = " / ".join(f"{dp2[c, 'trip']['ratio_vs_front_pct']:.1f}" for c in CHECK_CYCLES)
lines.append(f"| DP-II | 0 | - | {dp2_valid} | {dp2_check} | 0 |")
lines.append("")
lines.append(f"{equal} of {last - first + 1} seeds are DP-II's equal on every evaluation cycle.")
text = "\n".join(lines) + "\n"
(out / "summary.md").write_text(text)
print(text)
PY
