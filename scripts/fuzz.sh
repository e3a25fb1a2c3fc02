#!/usr/bin/env bash
# Long fuzzing run of every libFuzzer target of the export, the ECU receive path's
# (fuzz_ecu_rx) included (the tests run the step and network targets 10 s each, it 30 s):
#   bash scripts/fuzz.sh [SECONDS_PER_TARGET]      (default 600)
# Builds generated/fuzz/ with clang (ASan + UBSan) into results/fuzz/, runs each target
# for that long on its own corpus (kept between runs) and prints a summary table, also
# written to results/fuzz/summary.md. Any crash, sanitizer report or out-of-limit command
# stops the run with the reproducing input in results/fuzz/ (crash-*).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
SECONDS_PER_TARGET=${1:-600}
OUT=${ECOACC_FUZZ_OUT:-$ROOT/results/fuzz}
mkdir -p "$OUT"
make -s -C "$ROOT/generated" fuzz FUZZ_BUILD="$OUT/bin"
targets=$(cd "$ROOT/generated/fuzz" && ls fuzz_*.c | sed 's/\.c$//')
summary="$OUT/summary.md"
{
    echo "| target | seconds | executions | executions/s | corpus | crashes |"
    echo "| --- | ---: | ---: | ---: | ---: | ---: |"
} >"$summary"
for t in $targets; do
    mkdir -p "$OUT/corpus-$t"
    echo "fuzzing $t for $SECONDS_PER_TARGET s ..." >&2
    (cd "$OUT" && "$OUT/bin/$t" -max_total_time="$SECONDS_PER_TARGET" -print_final_stats=1 \
        "$OUT/corpus-$t") 2>"$OUT/$t.log" || {
        echo "$t: FAILED, see $OUT/$t.log" >&2
        tail -30 "$OUT/$t.log" >&2
        exit 1
    }
    runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$OUT/$t.log" | grep -o '[0-9]*$')
    rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$OUT/$t.log" | grep -o '[0-9]*$')
    corpus=$(ls "$OUT/corpus-$t" | wc -l)
    echo "| $t | $SECONDS_PER_TARGET | $runs | $rate | $corpus | 0 |" >>"$summary"
done
cat "$summary"
