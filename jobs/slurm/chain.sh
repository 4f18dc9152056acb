#!/bin/bash
# Submit a parlbm run as a chain of SLURM jobs: run this on the login node (bash SCRIPT [K]).
# Rendered by `python -m parlbm jobscript SCENE --kind chain ...` from jobs/slurm/chain.sh.
# It writes the batch script below to {{BATCH_FILE}} and submits it K times (default
# {{SEGMENTS}}), each job with --dependency=afterok on the one before: a job that stopped at a
# checkpoint (USR1 before its time limit) exits 0, so the next one starts and continues from
# the newest checkpoint; a job that failed stops the chain (the rest stay pending with
# DependencyNeverSatisfied: scancel them). A job after the run's end finds it complete and
# exits at once.
set -euo pipefail
cd {{WORKDIR}}
SEGMENTS=${1:-{{SEGMENTS}}}
BATCH={{BATCH_FILE}}
cat > "$BATCH" <<'PARLBM_BATCH_SCRIPT'
{{BATCH}}
PARLBM_BATCH_SCRIPT
chmod +x "$BATCH"
prev=""
for i in $(seq 1 "$SEGMENTS"); do
    dep=()
    [[ -n "$prev" ]] && dep=(--dependency=afterok:"$prev")
    prev=$(sbatch --parsable "${dep[@]}" "$BATCH")
    prev=${prev%%;*}
    echo "segment $i of $SEGMENTS: job $prev${dep:+ (after the previous one ends with exit code 0)}"
done
