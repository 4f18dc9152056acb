#!/usr/bin/env bash
# A one-node SLURM on localhost for the tests (tests/test_slurm.py):
#   tools/slurm_local.sh start    install slurm-wlm and munge if missing (apt, as root), write a
#                                 slurm.conf, start munged, slurmctld and slurmd; wait until the
#                                 node is idle. Prints the line that points the clients at it.
#   tools/slurm_local.sh stop     stop the three daemons started by `start`
#   tools/slurm_local.sh status   exit 0 when they run and the node answers
#   tools/slurm_local.sh env      print `export SLURM_CONF=...`
# Everything lives in $PARLBM_SLURM_DIR (default /tmp/parlbm-slurm): config, munge key and
# socket, state, logs, pid files. Nothing in /etc is changed and no system service is used
# (no systemd needed). The daemons run as root on ports 16817/16818, with cgroup-free
# proctrack/linuxproc and select/cons_tres over the machine's cores.
set -euo pipefail
DIR=${PARLBM_SLURM_DIR:-/tmp/parlbm-slurm}
CONF="$DIR/slurm.conf"
APT_PACKAGES="slurm-wlm munge"
CTLD_PORT=${PARLBM_SLURMCTLD_PORT:-16817}
SLURMD_PORT=${PARLBM_SLURMD_PORT:-16818}
export SLURM_CONF="$CONF"
say() { echo "[slurm_local] $*"; }
# shellcheck source=tools/apt_install.sh
source "$(dirname "$0")/apt_install.sh"

pid_alive() { [[ -f "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

install_packages() {
    command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        && command -v sbatch >/dev/null && return 0
    # shellcheck disable=SC2086
    apt_install slurm_local "SLURM and munge" $APT_PACKAGES || exit 1
}

write_config() {
    local host cpus
    host=$(hostname -s)
    # at least 2 CPUs (the tests run 2 tasks; config_overrides lets a smaller machine oversubscribe);
    # nproc without OMP_NUM_THREADS, which it would obey
    cpus=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)
    (( cpus < 2 )) && cpus=2
    mkdir -p "$DIR/munge" "$DIR/ctld" "$DIR/spool"
    chmod 700 "$DIR/munge"
    if [[ ! -s "$DIR/munge/munge.key" ]]; then
        dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
        chmod 600 "$DIR/munge/munge.key"
    fi
    cat > "$CONF" <<EOF
# written by tools/slurm_local.sh: one node on localhost
ClusterName=parlbm-local
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
AuthType=auth/munge
AuthInfo=socket=$DIR/munge/munge.socket,cred_expire=10
CredType=cred/munge
StateSaveLocation=$DIR/ctld
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
MpiDefault=none
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=10
MinJobAge=600
MessageTimeout=20
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

node_ready() {
    local state
    state=$(sinfo -h -N -o %T 2>/dev/null | head -1) || return 1
    [[ "$state" == idle* || "$state" == mix* || "$state" == alloc* ]]
}

start() {
    install_packages
    if pid_alive "$DIR/munged.pid" && pid_alive "$DIR/slurmctld.pid" && pid_alive "$DIR/slurmd.pid" && node_ready; then
        say "already running"
        echo "export SLURM_CONF=$CONF"
        return 0
    fi
    stop quiet
    write_config
    munged --socket="$DIR/munge/munge.socket" --key-file="$DIR/munge/munge.key" \
        --pid-file="$DIR/munged.pid" --log-file="$DIR/munged.log" --seed-file="$DIR/munge/munge.seed" --force
    slurmctld -f "$CONF" -c   # -c: clear the state of an earlier start (no old jobs)
    slurmd -f "$CONF" -N "$(hostname -s)"
    local i
    for i in $(seq 1 60); do
        if node_ready; then
            say "started: munged, slurmctld, slurmd ($(sinfo -h -N -o %c | head -1) CPUs) in $DIR"
            echo "export SLURM_CONF=$CONF"
            return 0
        fi
        sleep 0.5
    done
    # A node that came up down (an earlier start's state) is put back.
    scontrol update nodename="$(hostname -s)" state=resume >/dev/null 2>&1 || true
    for i in $(seq 1 20); do node_ready && { say "started"; echo "export SLURM_CONF=$CONF"; return 0; }; sleep 0.5; done
    echo "[slurm_local] the node did not become idle; logs in $DIR:" >&2
    tail -n 20 "$DIR"/slurmctld.log "$DIR"/slurmd.log >&2 || true
    stop quiet
    exit 1
}

stop() {
    local name pidf pid i
    if pid_alive "$DIR/slurmctld.pid"; then  # end this cluster's jobs first (their ranks too)
        squeue -h -o %i 2>/dev/null | xargs -r scancel 2>/dev/null || true
        for i in $(seq 1 40); do [[ -z "$(squeue -h -o %i 2>/dev/null)" ]] && break; sleep 0.25; done
    fi
    for name in slurmd slurmctld munged; do
        pidf="$DIR/$name.pid"
        if pid_alive "$pidf"; then
            pid=$(cat "$pidf")
            kill "$pid" 2>/dev/null || true
            for i in $(seq 1 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
            kill -0 "$pid" 2>/dev/null && kill -9 "$pid" 2>/dev/null || true
            [[ "${1:-}" == quiet ]] || say "stopped $name ($pid)"
        fi
        rm -f "$pidf"
    done
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) pid_alive "$DIR/munged.pid" && pid_alive "$DIR/slurmctld.pid" && pid_alive "$DIR/slurmd.pid" && node_ready ;;
    env) echo "export SLURM_CONF=$CONF" ;;
    *) echo "usage: tools/slurm_local.sh start|stop|status|env" >&2; exit 2 ;;
esac
