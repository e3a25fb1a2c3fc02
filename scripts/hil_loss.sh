#!/usr/bin/env bash
# Frame loss over seeds: the HiL with lost frames against the loss-free software loop.
#   bash scripts/hil_loss.sh [DROP] [FIRST_SEED] [LAST_SEED]       (default 0.05 1 10)
# One `ecoacc hil` batch per seed (every exported policy on HWFET, US06 and WLTC 3b, one
# user-mode Linux boot each where the kernel has no CAN), its JSON in results/hil-loss/
# (ECOACC_HIL_LOSS_OUT), then a table of the worst and the median km/kWh change against
# the loss-free software loop (sil_agreement) per policy and cycle, and the collisions,
# printed and written to summary.md there. POLICIES and CYCLES override the batch.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
DROP=${1:-0.05}
FIRST=${2:-1}
LAST=${3:-10}
POLICIES=${POLICIES:-dp1,dp2,adp,dqn,ddpg}
CYCLES=${CYCLES:-hwfet,us06,wltc3b}
OUT=${ECOACC_HIL_LOSS_OUT:-$ROOT/results/hil-loss}
ECOACC=${ECOACC:-$ROOT/.venv/bin/ecoacc}
PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p "$OUT"
for seed in $(seq "$FIRST" "$LAST"); do
    echo "seed $seed: ecoacc hil --policy $POLICIES --cycle $CYCLES --inject drop=$DROP,seed=$seed" >&2
    (cd "$ROOT" && "$ECOACC" hil -q --policy "$POLICIES" --cycle "$CYCLES" \
        --inject "drop=$DROP,seed=$seed" --json) >"$OUT/drop-$DROP-seed-$seed.json"
done
"$PYTHON" - "$OUT" "$DROP" "$FIRST" "$LAST" <<'EOF'
import json
import statistics
import sys
from pathlib import Path

out, drop, first, last = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
changes, collisions, cycles = {}, {}, []
for seed in range(first, last + 1):
    rows = json.loads((out / f"drop-{drop}-seed-{seed}.json").read_text())
    for row in rows if isinstance(rows, list) else [rows]:
        key = (row["policy"], row["cycle"])
        if row["cycle"] not in cycles:
            cycles.append(row["cycle"])
        changes.setdefault(key, []).append(row["sil_agreement"]["km_per_kWh_difference_pct"])
        collisions[key] = collisions.get(key, 0) + row["collisions"]
policies = list(dict.fromkeys(p for p, _ in changes))
lines = [
    f"drop={drop}, seeds {first}..{last}: km/kWh change against the loss-free software loop, "
    "worst (largest |change|) / median over the seeds; collisions over all runs",
    "",
    "| policy | " + " | ".join(cycles) + " | collisions |",
    "| --- | " + " | ".join("---:" for _ in cycles) + " | ---: |",
]
for p in policies:
    cells = []
    for c in cycles:
        values = changes[(p, c)]
        worst = max(values, key=abs)
        cells.append(f"{worst:+.2f} / {statistics.median(values):+.2f} %")
    lines.append(f"| {p} | " + " | ".join(cells) + f" | {sum(collisions[(p, c)] for c in cycles)} |")
text = "\n".join(lines) + "\n"
(out / "summary.md").write_text(text)
print(text)
EOF
