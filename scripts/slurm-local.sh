#!/usr/bin/env bash
# A single-node Slurm on this machine, for the tests and for trying `i2ploc study submit` on a laptop.
#
#   scripts/slurm-local.sh start    # munged + slurmctld + slurmd; prints the SLURM_CONF to export
#   scripts/slurm-local.sh status   # what runs, and sinfo
#   scripts/slurm-local.sh stop     # stops what `start` started, removes nothing else
#
# Needs root (slurmd runs jobs as their submitting user) and Debian's packages
#   apt-get install -y slurm-wlm munge
# Everything lives under one folder, I2PLOC_SLURM_DIR (default: /tmp/i2ploc-slurm): its own munge
# key and socket, slurm.conf, state, spool and logs. Nothing under /etc is read or changed, no
# systemd. `start` is idempotent: a running instance is left as it is and its SLURM_CONF printed.
#
# Environment: I2PLOC_SLURM_DIR, I2PLOC_SLURM_CPUS (CPUs of the node, default: nproc),
# I2PLOC_SLURM_PORT (slurmctld's port; slurmd uses the next one; default 6817).
#
# Settings and why: one node named $(hostname -s) (slurmd finds itself under that name) at
# 127.0.0.1; ProctrackType=proctrack/pgid and TaskPlugin=task/none (no cgroups needed, works in
# containers); SelectType=select/cons_tres with CR_CPU (CPUs are the consumable; memory is not
# tracked); SlurmUser=root; ReturnToService=2 (a node that was down comes back by itself); no
# accounting database (so `sacct` does not work: i2ploc never uses it).
set -euo pipefail

DIR=${I2PLOC_SLURM_DIR:-/tmp/i2ploc-slurm}
CPUS=${I2PLOC_SLURM_CPUS:-$(nproc)}
PORT=${I2PLOC_SLURM_PORT:-6817}
NODE=$(hostname -s)
CONF=$DIR/etc/slurm.conf
MUNGE_SOCKET=$DIR/munge/munge.socket
START_TIMEOUT_S=${I2PLOC_SLURM_START_TIMEOUT_S:-60}

say() { printf '[slurm-local] %s\n' "$*" >&2; }
die() { say "error: $*"; exit 1; }

alive() {  # alive PIDFILE: the process it names is running
    [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null
}

node_idle() {
    local state
    state=$(SLURM_CONF=$CONF sinfo -h -n "$NODE" -o '%t' 2>/dev/null | head -n1) || return 1
    case "$state" in idle|mix|alloc) return 0 ;; *) return 1 ;; esac
}

write_conf() {
    mkdir -p "$DIR/etc" "$DIR/state" "$DIR/spool" "$DIR/log" "$DIR/munge"
    chmod 700 "$DIR/munge"
    cat >"$CONF.new" <<EOF
# Written by scripts/slurm-local.sh: a single-node Slurm on localhost (tests, laptops).
ClusterName=i2ploc-local
SlurmctldHost=$NODE(127.0.0.1)
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$MUNGE_SOCKET
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/pgid
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
SlurmdParameters=config_overrides
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
# Scheduling passes often, so a released job starts within seconds.
SchedulerParameters=sched_interval=2
KillWait=30
MinJobAge=600
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$CPUS State=UNKNOWN
PartitionName=local Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
    mv "$CONF.new" "$CONF"
}

start() {
    [ "$(id -u)" = 0 ] || die "run as root (slurmd starts jobs as their user)"
    for exe in munged slurmctld slurmd sinfo; do
        command -v "$exe" >/dev/null || die "$exe not found: apt-get install -y slurm-wlm munge"
    done
    if alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" && node_idle; then
        say "already running (node $NODE)"
        echo "export SLURM_CONF=$CONF"
        return 0
    fi
    mkdir -p "$DIR"
    write_conf
    if ! alive "$DIR/munge/munged.pid"; then
        if [ ! -s "$DIR/munge/munge.key" ]; then  # a key of our own: the system's is left alone
            dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
            chmod 400 "$DIR/munge/munge.key"
        fi
        rm -f "$MUNGE_SOCKET" "$MUNGE_SOCKET.lock"
        munged --force --key-file="$DIR/munge/munge.key" --socket="$MUNGE_SOCKET" \
            --pid-file="$DIR/munge/munged.pid" --log-file="$DIR/log/munged.log" \
            --seed-file="$DIR/munge/munged.seed"
    fi
    export SLURM_CONF=$CONF
    # -c: a clean start (no jobs from an earlier instance); -i: ignore a stale state file
    alive "$DIR/slurmctld.pid" || slurmctld -c -i -f "$CONF"
    alive "$DIR/slurmd.pid" || slurmd -f "$CONF" -N "$NODE"
    local waited=0
    until node_idle; do
        if [ "$waited" -ge 5 ] && ! { alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid"; }; then
            say "slurmctld or slurmd exited (port $PORT or $((PORT + 1)) taken by another Slurm?):"
            tail -n 20 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2 || true
            exit 1
        fi
        if [ "$waited" -ge "$START_TIMEOUT_S" ]; then
            say "the node did not become idle within ${START_TIMEOUT_S} s; sinfo says:"
            sinfo -N -l >&2 || true
            tail -n 20 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2 || true
            exit 1
        fi
        # a node that registered as down (e.g. after an unclean stop) is brought back
        scontrol update NodeName="$NODE" State=RESUME >/dev/null 2>&1 || true
        sleep 1
        waited=$((waited + 1))
    done
    say "node $NODE idle with $CPUS CPUs, partition 'local' (logs: $DIR/log)"
    echo "export SLURM_CONF=$CONF"
}

stop_one() {  # stop_one NAME PIDFILE
    local pidfile=$2 pid
    alive "$pidfile" || { rm -f "$pidfile"; return 0; }
    pid=$(cat "$pidfile")
    kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 1 50); do
        kill -0 "$pid" 2>/dev/null || { say "stopped $1 ($pid)"; rm -f "$pidfile"; return 0; }
        sleep 0.2
    done
    kill -KILL "$pid" 2>/dev/null || true
    say "killed $1 ($pid)"
    rm -f "$pidfile"
}

stop() {
    if alive "$DIR/slurmctld.pid" && [ -f "$CONF" ]; then  # jobs first, while slurmd can still end them
        SLURM_CONF=$CONF scancel --full --quiet --user=root 2>/dev/null || true
        # slurmd sends SIGKILL KillWait (30 s) after SIGTERM: wait for that, or the jobs outlive it
        for _ in $(seq 1 90); do
            [ -z "$(SLURM_CONF=$CONF squeue -h -o %i 2>/dev/null)" ] && break
            sleep 1
        done
    fi
    stop_one slurmd "$DIR/slurmd.pid"
    stop_one slurmctld "$DIR/slurmctld.pid"
    stop_one munged "$DIR/munge/munged.pid"
}

status() {
    local rc=0
    for p in munged:"$DIR/munge/munged.pid" slurmctld:"$DIR/slurmctld.pid" slurmd:"$DIR/slurmd.pid"; do
        if alive "${p#*:}"; then echo "${p%%:*}: running ($(cat "${p#*:}"))"; else echo "${p%%:*}: not running"; rc=1; fi
    done
    if [ "$rc" = 0 ]; then
        SLURM_CONF=$CONF sinfo -N -l
        echo "export SLURM_CONF=$CONF"
    fi
    return "$rc"
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 {start|stop|status}" >&2; exit 2 ;;
esac
