#!/usr/bin/env bash
# A one-node Slurm on this machine, for the cluster tests (pytest -m cluster) and for trying sweeps before a real
# cluster (docs/cluster.md). Debian or Ubuntu, as root (or with sudo):
#
#   bash scripts/slurm_local.sh start    # install slurm-wlm and munge if missing, configure, start, wait until idle
#   bash scripts/slurm_local.sh status   # the daemons and sinfo; exit status 0 when the node is up
#   bash scripts/slurm_local.sh stop     # cancel the local cluster's jobs, stop slurmd, slurmctld and munged
#
# start is idempotent: a running cluster is left as it is (its config is rewritten only when it differs, and the
# daemons are then restarted). The cluster keeps no accounting (no slurmdbd): sacct does not work on it, as on
# many small clusters. One partition, "local", the default, so sbatch needs no --partition. The config is
# /etc/slurm/slurm.conf; one that this script did not write (a real cluster's) is never touched.
set -euo pipefail

PARTITION=local
CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
MARK="# written by scripts/slurm_local.sh"
STATE=/var/lib/slurm-local
LOGS=/var/log/slurm-local
RUN=/run/slurm-local
CTLD_PID=$RUN/slurmctld.pid
SLURMD_PID=$RUN/slurmd.pid
WAIT_S=${SLURM_LOCAL_WAIT_S:-120}   # how long start waits for the node to be idle

say() { echo "slurm_local: $*"; }
die() { echo "slurm_local: error: $*" >&2; exit 1; }

as_root() {
    if [ "$(id -u)" = 0 ]; then "$@"
    elif command -v sudo > /dev/null; then sudo "$@"
    else die "run as root (or install sudo): $*"
    fi
}

alive() {  # alive <pid file>: the pid it names is a live process
    [ -s "$1" ] && as_root kill -0 "$(cat "$1")" 2> /dev/null
}

install_packages() {
    if command -v slurmctld > /dev/null && command -v slurmd > /dev/null && command -v munged > /dev/null; then
        return
    fi
    command -v apt-get > /dev/null || die "slurm-wlm and munge are missing and there is no apt-get: install Slurm and munge by hand"
    say "installing slurm-wlm and munge (apt-get)"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge > /dev/null
}

config() {  # the slurm.conf for this machine, on stdout
    local host cpus memory_mb
    host=$(hostname -s)
    cpus=$(nproc)
    # 90 % of the memory, so slurmd never finds less than configured (which would drain the node)
    memory_mb=$(awk '/^MemTotal:/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)
    cat << EOF
$MARK: a one-node Slurm for tests and trials (docs/cluster.md)
ClusterName=inspection-local
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
# a job step's credential lives 30 s (120 by default), and a requeued job waits as long before it starts again
AuthInfo=cred_expire=30
StateSaveLocation=$STATE/slurmctld
SlurmdSpoolDir=$STATE/slurmd
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
# no cgroups: works in containers and VMs without a systemd or a delegated cgroup tree
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
# a node that was down comes back by itself once its slurmd answers
ReturnToService=2
SlurmdTimeout=300
SlurmctldTimeout=120
InactiveLimit=0
# scancel sends SIGTERM, then SIGKILL after KillWait seconds (30 by default; less here, so tests wait less)
KillWait=10
MinJobAge=300
MpiDefault=none
# no accounting: no slurmdbd, sacct answers with an error (the project's Slurm launcher does without it)
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$memory_mb State=UNKNOWN
PartitionName=$PARTITION Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

write_config() {  # 0 when the config changed
    if [ -e "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
        die "$CONF exists and was not written by this script (a real cluster's?): leaving it alone; move it away to use the local cluster"
    fi
    local wanted
    wanted=$(config)
    if [ -e "$CONF" ] && [ "$(cat "$CONF")" = "$wanted" ]; then
        return 1
    fi
    as_root mkdir -p "$CONF_DIR"
    printf '%s\n' "$wanted" | as_root tee "$CONF.tmp" > /dev/null
    as_root mv "$CONF.tmp" "$CONF"
    say "wrote $CONF ($(nproc) CPUs, partition $PARTITION)"
    return 0
}

start_munge() {
    if munge -n 2> /dev/null | unmunge > /dev/null 2>&1; then
        return
    fi
    if [ ! -s /etc/munge/munge.key ]; then
        as_root mkdir -p /etc/munge
        as_root sh -c 'dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2> /dev/null'
        as_root chown munge:munge /etc/munge/munge.key
        as_root chmod 400 /etc/munge/munge.key
    fi
    as_root mkdir -p /run/munge /var/log/munge /var/lib/munge
    as_root chown munge:munge /run/munge /var/log/munge /var/lib/munge
    as_root runuser -u munge -- /usr/sbin/munged
    for _ in $(seq 50); do
        munge -n 2> /dev/null | unmunge > /dev/null 2>&1 && return
        sleep 0.1
    done
    die "munged does not answer (see /var/log/munge/munged.log)"
}

stop_daemon() {  # stop_daemon <name> <pid file>
    if alive "$2"; then
        local pid
        pid=$(cat "$2")
        as_root kill "$pid"
        for _ in $(seq 100); do
            as_root kill -0 "$pid" 2> /dev/null || break
            sleep 0.1
        done
        as_root kill -0 "$pid" 2> /dev/null && as_root kill -9 "$pid"
        say "stopped $1 (pid $pid)"
    fi
    as_root rm -f "$2"
}

node_state() {
    sinfo -h -N -p "$PARTITION" -o "%T" 2> /dev/null | head -n 1
}

start() {
    install_packages
    local changed=false
    write_config && changed=true
    as_root mkdir -p "$STATE/slurmctld" "$STATE/slurmd" "$LOGS" "$RUN"
    start_munge
    if $changed; then  # daemons of an older config read the new one only when restarted
        stop_daemon slurmd "$SLURMD_PID"
        stop_daemon slurmctld "$CTLD_PID"
    fi
    if ! alive "$CTLD_PID"; then
        as_root slurmctld
        say "started slurmctld"
    fi
    if ! alive "$SLURMD_PID"; then
        as_root slurmd
        say "started slurmd"
    fi
    local state=""
    for _ in $(seq "$((WAIT_S * 2))"); do
        state=$(node_state)
        case "$state" in
            idle|mixed|allocated|completing) say "node $(hostname -s) is $state (partition $PARTITION)"; return ;;
            drained*|draining*|down*)
                # e.g. down after a restart with ReturnToService unmet: resume it once, then keep waiting
                as_root scontrol update NodeName="$(hostname -s)" State=RESUME 2> /dev/null || true ;;
        esac
        sleep 0.5
    done
    echo "--- $LOGS/slurmctld.log" >&2; as_root tail -n 20 "$LOGS/slurmctld.log" >&2 || true
    echo "--- $LOGS/slurmd.log" >&2; as_root tail -n 20 "$LOGS/slurmd.log" >&2 || true
    die "the node is not idle after ${WAIT_S} s (sinfo says '${state:-nothing}')"
}

stop() {
    if alive "$CTLD_PID"; then
        local jobs
        jobs=$(squeue -h -o %A 2> /dev/null || true)
        if [ -n "$jobs" ]; then
            # shellcheck disable=SC2086
            as_root scancel $jobs || true
            say "cancelled jobs: $(echo $jobs | tr '\n' ' ')"
        fi
    fi
    stop_daemon slurmd "$SLURMD_PID"
    stop_daemon slurmctld "$CTLD_PID"
    stop_daemon munged /run/munge/munged.pid
}

status() {
    local up=0
    for daemon in "slurmctld:$CTLD_PID" "slurmd:$SLURMD_PID" "munged:/run/munge/munged.pid"; do
        if alive "${daemon#*:}"; then
            say "${daemon%%:*} running (pid $(cat "${daemon#*:}"))"
        else
            say "${daemon%%:*} not running"; up=1
        fi
    done
    [ "$up" = 0 ] && sinfo -N -p "$PARTITION"
    [ "$up" = 0 ] && [ -n "$(node_state)" ]
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: bash scripts/slurm_local.sh start|stop|status" >&2; exit 2 ;;
esac
