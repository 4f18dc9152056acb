#!/bin/bash
# parlbm parameter or resolution study as a SLURM job array. Rendered by
# `python -m parlbm jobscript SCENE --array KEY=V1,V2,...` from jobs/slurm/array.sbatch.
# Array task i runs the scene with --set KEY=VALUES[i] into OUT/NAMES[i]. Each task
# checkpoints on USR1 {{SIGNAL_SECONDS}} s before its limit and exits 0; submitting the same
# script again continues every unfinished task from its newest checkpoint
# (`sbatch --array=2,5 SCRIPT` reruns only those).
#SBATCH --job-name={{JOB_NAME}}
#SBATCH --array=0-{{ARRAY_LAST}}
#SBATCH --nodes={{NODES}}
#SBATCH --ntasks-per-node={{TASKS_PER_NODE}}
#SBATCH --cpus-per-task={{CPUS_PER_TASK}}
#SBATCH --time={{TIME}}
#SBATCH --signal=B:USR1@{{SIGNAL_SECONDS}}
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%A_%a.out
#SBATCH --chdir={{WORKDIR}}
{{SBATCH_EXTRA}}
set -uo pipefail
cd {{WORKDIR}} || exit 1
PYTHON={{PYTHON}}
SCENE={{SCENE}}
KEY={{ARRAY_KEY}}
VALUES=({{ARRAY_VALUES}})
NAMES=({{ARRAY_NAMES}})
SETS=({{SETS}})
TASK=${SLURM_ARRAY_TASK_ID:-0}
VALUE=${VALUES[$TASK]}
OUT={{OUT}}/${NAMES[$TASK]}

export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-{{CPUS_PER_TASK}}}
export SRUN_CPUS_PER_TASK=$NUMBA_NUM_THREADS OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1

RESTART=()
if compgen -G "$OUT/checkpoints/*/COMPLETE" >/dev/null; then
    RESTART=(--restart "$OUT/checkpoints")
    echo "parlbm array task $TASK: continuing from the newest checkpoint in $OUT/checkpoints"
fi
echo "parlbm array task $TASK: $KEY = $VALUE -> $OUT"

SIGNALS=0
SRUN_PID=""
forward() {
    SIGNALS=$((SIGNALS + 1))
    echo "parlbm array task $TASK: SIG$1 received, the run checkpoints and stops"
    [[ -n "$SRUN_PID" ]] && kill -s "$1" "$SRUN_PID" 2>/dev/null
}
trap 'forward USR1' USR1
trap 'forward TERM' TERM

srun --mpi={{MPI}} --kill-on-bad-exit=1 "$PYTHON" -m parlbm run "$SCENE" --out "$OUT" --set "$KEY=$VALUE" \
    "${SETS[@]}" "${RESTART[@]}" &
SRUN_PID=$!
while :; do
    seen=$SIGNALS
    RC=0
    wait "$SRUN_PID" || RC=$?
    (( SIGNALS != seen && RC > 128 )) || break
done
if (( RC == 0 && SIGNALS == 0 )); then
    "$PYTHON" -m parlbm report "$OUT" || echo "parlbm array task $TASK: the report failed"
fi
echo "parlbm array task $TASK: exit code $RC"
exit "$RC"
