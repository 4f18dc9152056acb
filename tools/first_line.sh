#!/usr/bin/env bash
# Seconds from the start of `parlbm run` to its first progress line (the README's "first run"
# figure): tools/first_line.sh [RANKS] [SCENE]. Runs the scene for 3 steps into a temporary folder.
set -euo pipefail
cd "$(dirname "$0")/.."
RANKS=${1:-2}
SCENE=${2:-jobs/scenes/dam_break.toml}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
THREADS=$(( $(nproc) / RANKS )); (( THREADS < 1 )) && THREADS=1
t0=$(date +%s.%N)
NUMBA_NUM_THREADS=$THREADS MPIEXEC_TIMEOUT=600 .venv/bin/mpiexec -n "$RANKS" .venv/bin/python -m parlbm run "$SCENE" \
    --out "$OUT/run" --steps 3 | while IFS= read -r line; do
    now=$(date +%s.%N)
    printf '%6.1f s  %s\n' "$(echo "$now - $t0" | bc)" "$line"
done
