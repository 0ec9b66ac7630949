#!/usr/bin/env bash
# A single-node Slurm on this machine, for robustrack's end-to-end tests of `sweep --cluster slurm`.
#
#   scripts/slurm_local.sh start    install slurm-wlm and munge if needed (apt-get, as root), then start
#                                   munged (as the munge user), slurmctld and slurmd on 127.0.0.1
#   scripts/slurm_local.sh status   exit 0 if the controller answers and the node is up
#   scripts/slurm_local.sh stop     stop the three daemons this script started (by their pid files)
#
# Partitions: "debug" (the default, up) and "down" (state DOWN: a job there never starts, for the
# "no worker within --worker-timeout" test). One node, "localhost" at 127.0.0.1, with this machine's cores
# and 90 % of its memory. Tested with Debian 12's Slurm 22.05 running as root: no cgroups
# (proctrack/linuxproc, task/none, no cgroup.conf), and nothing listens beyond 127.0.0.1
# (CommunicationParameters=NoCtldInAddrAny,NoInAddrAny; the node's and controller's address 127.0.0.1).
# The configuration goes to /etc/slurm/slurm.conf (where sbatch, squeue and scancel look for it); a
# slurm.conf this script did not write is never replaced. State and logs: $ROBUSTRACK_SLURM_DIR
# (default /tmp/robustrack-slurm).
set -euo pipefail

STATE="${ROBUSTRACK_SLURM_DIR:-/tmp/robustrack-slurm}"
CONF=/etc/slurm/slurm.conf
MARK="# written by robustrack scripts/slurm_local.sh"
MUNGE_PID=/run/munge/munged.pid
MUNGE_SOCKET=/run/munge/munge.socket.2

say() { echo "slurm_local: $*" >&2; }

install_packages() {
    if command -v slurmctld > /dev/null && command -v slurmd > /dev/null && command -v munged > /dev/null; then
        return
    fi
    [ "$(id -u)" -eq 0 ] || { say "slurm-wlm and munge are not installed; run as root to install them"; exit 2; }
    say "installing slurm-wlm and munge (apt-get)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge > /dev/null
}

write_conf() {
    if [ -e "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
        say "$CONF exists and was not written by this script: not replacing it"; exit 2
    fi
    local cpus mem
    cpus="$(nproc)"
    mem="$(awk '/MemTotal/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)"  # MB
    mkdir -p "$STATE/ctld" "$STATE/d" /etc/slurm
    cat > "$CONF" <<EOF
$MARK
ClusterName=robustrack
SlurmctldHost=localhost(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=6817
SlurmdPort=6818
AuthType=auth/munge
CommunicationParameters=NoCtldInAddrAny,NoInAddrAny
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/slurmctld.log
SlurmdLogFile=$STATE/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
# A cancelled job's processes get SIGTERM, then SIGKILL this many seconds later.
KillWait=5
NodeName=localhost NodeAddr=127.0.0.1 NodeHostname=localhost CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
PartitionName=down Nodes=localhost MaxTime=INFINITE State=DOWN
EOF
}

alive() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2> /dev/null; }

start_munge() {
    if alive "$MUNGE_PID"; then return; fi
    mkdir -p /run/munge && chown munge:munge /run/munge && chmod 0755 /run/munge
    [ -s /etc/munge/munge.key ] || runuser -u munge -- mungekey --create
    runuser -u munge -- /usr/sbin/munged
    mkdir -p "$STATE" && touch "$STATE/munge.ours"  # stop ends a munged only if this script started it
    wait_for "munged" test -S "$MUNGE_SOCKET"
}

wait_for() {  # wait_for WHAT COMMAND...: poll COMMAND for up to 30 s
    local what="$1"
    shift
    for _ in $(seq 300); do
        if "$@" > /dev/null 2>&1; then return 0; fi
        sleep 0.1
    done
    say "$what did not come up within 30 s (logs: $STATE)"
    exit 1
}

node_up() { sinfo -h -n localhost -p debug -o %t | grep -qE '^(idle|mix|alloc)'; }

start() {
    install_packages
    write_conf
    start_munge
    alive "$STATE/slurmctld.pid" || slurmctld
    wait_for "slurmctld" scontrol ping
    alive "$STATE/slurmd.pid" || slurmd -N localhost
    wait_for "the node" node_up
    say "up: $(sinfo -h -o '%P %a %D %t' | tr '\n' ';')"
}

stop() {
    local f
    local pids=("$STATE/slurmd.pid" "$STATE/slurmctld.pid")
    [ -e "$STATE/munge.ours" ] && pids+=("$MUNGE_PID")
    for f in "${pids[@]}"; do
        if alive "$f"; then
            local pid
            pid="$(cat "$f")"
            kill "$pid"
            for _ in $(seq 100); do kill -0 "$pid" 2> /dev/null || break; sleep 0.1; done
        fi
    done
    rm -f "$STATE/munge.ours"
    say "stopped"
}

status() {
    scontrol ping > /dev/null 2>&1 && node_up || { say "not running"; exit 1; }
    sinfo -h -o '%P %a %D %t'
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
