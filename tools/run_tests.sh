#!/usr/bin/env bash
# The test command: set-up (idempotent), serial tests, then MPI tests on 2 and 3 ranks.
# Exits non-zero if any part fails, if no test ran, or if MPI tests were skipped for lack of
# --with-mpi. Usage: tools/run_tests.sh [fast|slow]   (slow: only the tests marked slow)
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
PY=.venv/bin/python
MPIEXEC=.venv/bin/mpiexec
CORES=$(nproc)
MODE=${1:-fast}
REPORTS=$(mktemp -d)
SLURM_STARTED=0
trap 'rm -rf "$REPORTS"; (( SLURM_STARTED )) && tools/slurm_local.sh stop' EXIT
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
MARK="not slow"
[[ "$MODE" == slow ]] && MARK="slow"

# A one-node SLURM on localhost for tests/test_slurm.py (installs slurm-wlm and munge if missing);
# stopped by the trap above. If it cannot start, the test says why.
if [[ "$MODE" != slow ]] && ! tools/slurm_local.sh status >/dev/null 2>&1; then
    if tools/slurm_local.sh start; then SLURM_STARTED=1; else echo "== SLURM did not start: see tests/test_slurm.py"; fi
fi
export SLURM_CONF=${PARLBM_SLURM_DIR:-/tmp/parlbm-slurm}/slurm.conf

echo "== serial tests ($MARK), NUMBA_NUM_THREADS=$CORES"
NUMBA_NUM_THREADS=$CORES timeout -k 10 2400 "$PY" -m pytest -q -m "not mpi and ($MARK)" tests \
    --timeout=1200 --junitxml="$REPORTS/serial.xml"
"$PY" tools/junit_check.py "$REPORTS/serial.xml" serial

for n in 2 3; do
    threads=$(( CORES / n )); (( threads < 1 )) && threads=1
    echo "== MPI tests on $n ranks ($MARK), NUMBA_NUM_THREADS=$threads"
    # timeout: a rank that dies before MPI starts can hang the others (SETUP-NOTES).
    NUMBA_NUM_THREADS=$threads MPIEXEC_TIMEOUT=1500 timeout -k 10 1560 \
        "$MPIEXEC" -n "$n" "$PY" -m pytest -q -m "mpi and ($MARK)" --with-mpi tests/mpi \
        -p no:cacheprovider --timeout=800 --timeout-method=thread \
        --junitxml="$REPORTS/mpi$n-rankRANK.xml" || { echo "MPI tests on $n ranks failed"; exit 1; }
    "$PY" tools/junit_check.py "$REPORTS"/mpi$n-rank*.xml "mpi-$n"
done
echo "== all tests passed"
