#!/bin/bash
# parlbm production job (SLURM). Rendered by `python -m parlbm jobscript SCENE ...` from
# jobs/slurm/batch.sbatch; docs/slurm.md explains each part.
#
# {{SIGNAL_SECONDS}} s before the time limit SLURM sends USR1 to this batch shell (B:), which
# forwards it to srun and so to every rank: the run writes a checkpoint and exits 0. The next
# job of the same script (sbatch it again, a chain, or a requeue) goes on from the newest
# complete checkpoint in OUT/checkpoints, bit for bit.
#SBATCH --job-name={{JOB_NAME}}
#SBATCH --nodes={{NODES}}
#SBATCH --ntasks-per-node={{TASKS_PER_NODE}}
#SBATCH --cpus-per-task={{CPUS_PER_TASK}}
#SBATCH --time={{TIME}}
#SBATCH --signal=B:USR1@{{SIGNAL_SECONDS}}
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out
#SBATCH --chdir={{WORKDIR}}
{{SBATCH_EXTRA}}
set -uo pipefail
cd {{WORKDIR}} || exit 1
PYTHON={{PYTHON}}
SCENE={{SCENE}}
OUT={{OUT}}
SETS=({{SETS}})
# 1: after a stop by the signal, requeue this job (same job id) to go on; 0: resubmit by hand
REQUEUE=${PARLBM_REQUEUE:-{{REQUEUE}}}

# One numba thread per core of a rank (srun does not inherit --cpus-per-task from sbatch).
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-{{CPUS_PER_TASK}}}
export SRUN_CPUS_PER_TASK=$NUMBA_NUM_THREADS OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1

RESTART=()
if compgen -G "$OUT/checkpoints/*/COMPLETE" >/dev/null; then
    RESTART=(--restart "$OUT/checkpoints")
    echo "parlbm job ${SLURM_JOB_ID:-?}: continuing from the newest checkpoint in $OUT/checkpoints"
fi

SIGNALS=0
SRUN_PID=""
forward() {  # the batch shell got $1: pass it on to the ranks (they checkpoint and stop)
    SIGNALS=$((SIGNALS + 1))
    echo "parlbm job ${SLURM_JOB_ID:-?}: SIG$1 received, the run checkpoints and stops"
    [[ -n "$SRUN_PID" ]] && kill -s "$1" "$SRUN_PID" 2>/dev/null
}
trap 'forward USR1' USR1
trap 'forward TERM' TERM

srun --mpi={{MPI}} --kill-on-bad-exit=1 "$PYTHON" -m parlbm run "$SCENE" --out "$OUT" "${SETS[@]}" "${RESTART[@]}" &
SRUN_PID=$!
while :; do  # a trapped signal interrupts `wait`: wait again for srun's own exit code
    seen=$SIGNALS
    RC=0
    wait "$SRUN_PID" || RC=$?
    (( SIGNALS != seen && RC > 128 )) || break
done

if (( RC == 0 && SIGNALS == 0 )); then
    "$PYTHON" -m parlbm report "$OUT" || echo "parlbm job: the report failed (the run itself is complete)"
elif (( RC == 0 )) && [[ "$REQUEUE" == 1 && -n "${SLURM_JOB_ID:-}" ]]; then
    echo "parlbm job $SLURM_JOB_ID: stopped at a checkpoint; requeued to go on"
    scontrol requeue "$SLURM_JOB_ID"
fi
echo "parlbm job ${SLURM_JOB_ID:-?}: exit code $RC"
exit "$RC"
