#!/usr/bin/env bash
# A single-node Slurm on this machine, for tests and for trying `flowreel run --executor slurm`.
#
#   bash scripts/cluster.sh up     install Debian's slurm-wlm + munge where missing (apt-get), write a
#                                  minimal slurm.conf for this host's CPUs and memory, start munged,
#                                  slurmctld and slurmd (no systemd, no cgroups), wait until `sinfo`
#                                  shows the node idle. Idempotent: a running cluster is left alone.
#   bash scripts/cluster.sh down   stop the daemons it started (by their pid files).
#   bash scripts/cluster.sh status one line: the node's state (exit 0), or "no node" (exit 1).
#
# Accounting (slurmdbd, sacct) is not set up: flowreel asks squeue and `scontrol show job` instead.
# A slurm.conf that this script did not write is never replaced.
set -euo pipefail

CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
MARK="# written by flowreel scripts/cluster.sh"
STATE=/var/lib/slurm
LOGS=/var/log/slurm
RUN=/run/slurm
NODE=$(hostname -s)

say() { echo "cluster.sh: $*" >&2; }
die() { say "$*"; exit 1; }

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then sudo -n "$@"
    else die "needs root (or password-less sudo) to $*"
    fi
}

install_packages() {
    local missing=()
    command -v slurmctld >/dev/null || missing+=(slurmctld)
    command -v slurmd >/dev/null || missing+=(slurmd)
    command -v sbatch >/dev/null || missing+=(slurm-client)
    command -v munged >/dev/null || missing+=(munge)
    [ ${#missing[@]} -eq 0 ] && return 0
    command -v apt-get >/dev/null || die "slurm is not installed and there is no apt-get (install: ${missing[*]})"
    say "installing ${missing[*]} (apt-get)"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null \
        || { as_root apt-get update -q >/dev/null && \
             as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null; } \
        || die "apt-get could not install ${missing[*]}"
}

write_conf() {
    if [ -f "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
        say "keeping $CONF (not written by this script)"; return 0
    fi
    local cpus mem_mb
    cpus=$(nproc --all)
    mem_mb=$(awk '/MemTotal/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)  # leave 10% to the system
    as_root mkdir -p "$CONF_DIR" "$STATE/slurmctld" "$STATE/slurmd" "$LOGS" "$RUN"
    local tmp
    tmp=$(mktemp)
    cat >"$tmp" <<CONF
$MARK (cpus=$cpus, memory=${mem_mb} MB)
ClusterName=flowreel
SlurmctldHost=$NODE
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
MinJobAge=600
KillWait=20
SchedulerParameters=defer_batch=0
StateSaveLocation=$STATE/slurmctld
SlurmdSpoolDir=$STATE/slurmd
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
NodeName=$NODE CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
    if ! cmp -s "$tmp" "$CONF" 2>/dev/null; then
        as_root install -m 0644 "$tmp" "$CONF"
        say "wrote $CONF"
    fi
    rm -f "$tmp"
}

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

start_munge() {
    if munge -n </dev/null >/dev/null 2>&1; then return 0; fi
    as_root mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
    if [ ! -s /etc/munge/munge.key ]; then
        if command -v mungekey >/dev/null; then as_root mungekey --create --force >/dev/null 2>&1 || true; fi
        [ -s /etc/munge/munge.key ] || as_root dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    fi
    if id munge >/dev/null 2>&1; then
        as_root chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
        as_root chmod 0400 /etc/munge/munge.key
        as_root chmod 0700 /etc/munge /var/log/munge
        as_root chmod 0755 /run/munge
        as_root runuser -u munge -- munged || die "munged did not start (see /var/log/munge/munged.log)"
    else
        as_root munged --force || die "munged did not start"
    fi
    for _ in $(seq 50); do munge -n </dev/null >/dev/null 2>&1 && return 0; sleep 0.1; done
    die "munged started but does not answer"
}

# (no controller answering yet: empty, not an error that set -e would stop on)
node_state() { sinfo -h -N -n "$NODE" -o '%T' 2>/dev/null | head -1 || true; }

up() {
    install_packages
    write_conf
    start_munge
    alive "$RUN/slurmctld.pid" || as_root slurmctld || die "slurmctld did not start (see $LOGS/slurmctld.log)"
    alive "$RUN/slurmd.pid" || as_root slurmd || die "slurmd did not start (see $LOGS/slurmd.log)"
    local state=""
    for _ in $(seq 120); do
        state=$(node_state)
        case "$state" in
            idle|mixed|allocated|completing) say "node $NODE is $state"; return 0 ;;
            down*|drain*|drained*) as_root scontrol update nodename="$NODE" state=resume 2>/dev/null || true ;;
        esac
        sleep 0.5
    done
    die "the node did not become idle within 60 s (state: ${state:-none}; see $LOGS/)"
}

down() {
    local f pid
    for f in "$RUN/slurmd.pid" "$RUN/slurmctld.pid"; do
        if alive "$f"; then pid=$(cat "$f"); as_root kill "$pid"; fi
    done
    for _ in $(seq 50); do alive "$RUN/slurmd.pid" || alive "$RUN/slurmctld.pid" || break; sleep 0.2; done
    if [ -f /run/munge/munged.pid ] && kill -0 "$(cat /run/munge/munged.pid)" 2>/dev/null; then
        as_root kill "$(cat /run/munge/munged.pid)"
    fi
    say "stopped"
}

case "${1:-}" in
    up) up ;;
    down) down ;;
    status) command -v sinfo >/dev/null || die "slurm is not installed"; s=$(node_state); echo "${s:-no node}"; [ -n "$s" ] ;;
    *) echo "usage: bash scripts/cluster.sh up|down|status" >&2; exit 2 ;;
esac
