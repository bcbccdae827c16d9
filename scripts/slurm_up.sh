#!/usr/bin/env bash
# Start a throw-away single-node SLURM cluster on this machine, for trying the sweep's SLURM
# path (hydra/launcher=slurm) on a laptop or in CI. Needs root (SlurmUser=root) and, when the
# daemons are missing, apt-get (Debian/Ubuntu: slurm-wlm and munge, about 30 s).
#
#   scripts/slurm_up.sh                 # prints the cluster directory; then:
#   . /tmp/slurm_up.XXXXXX/env          # exports SLURM_CONF (sinfo, sbatch, the tests use it)
#   scripts/slurm_down.sh               # stops the daemons (reads SLURM_CONF, or pass the dir)
#
# Everything lives in one temporary directory (SLURM_UP_DIR to choose it): slurm.conf, its own
# munge key and socket, state, spool, logs and pid files; nothing under /etc is written, and a
# SLURM or munge already on the machine is left alone. The last line of stdout is the directory.
# Exit status: 0 cluster up (node idle), 3 SLURM cannot be installed here (the reason is on
# stderr), 1 anything else.
set -euo pipefail

say() { printf 'slurm_up: %s\n' "$*" >&2; }
unavailable() {
    say "SLURM unavailable: $*"
    exit 3
}

# -- 1. the packages --------------------------------------------------------------------------
missing=()
for daemon in slurmctld slurmd munged; do
    command -v "$daemon" >/dev/null 2>&1 || PATH="$PATH:/usr/sbin" command -v "$daemon" \
        >/dev/null 2>&1 || missing+=("$daemon")
done
export PATH="$PATH:/usr/sbin"
if [ "${#missing[@]}" -gt 0 ]; then
    [ "$(id -u)" -eq 0 ] || unavailable "${missing[*]} not installed and not root (apt-get needs root)"
    command -v apt-get >/dev/null 2>&1 || unavailable "${missing[*]} not installed and no apt-get"
    say "installing slurm-wlm and munge with apt-get"
    log=$(mktemp)
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        --no-install-recommends slurm-wlm munge; } >"$log" 2>&1; then
        tail -n 20 "$log" >&2
        rm -f "$log"
        unavailable "apt-get install slurm-wlm munge failed"
    fi
    rm -f "$log"
fi
[ "$(id -u)" -eq 0 ] || unavailable "the daemons run as root here (SlurmUser=root); run as root"

# -- 2. the configuration, in a fresh directory -----------------------------------------------
dir=${SLURM_UP_DIR:-$(mktemp -d /tmp/slurm_up.XXXXXX)}
mkdir -p "$dir"/{state,spool,log}
chmod 711 "$dir" # munged wants its socket directory searchable
node=$(hostname -s)

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
ctld_port=${SLURM_UP_CTLD_PORT:-$(free_port)}
slurmd_port=${SLURM_UP_SLURMD_PORT:-$(free_port)}

# the node line as slurmd detects it (CPUs, sockets, cores, RealMemory), named after this host
node_line=$(slurmd -C | head -n 1)
[[ $node_line == NodeName=* ]] || { say "slurmd -C printed: $node_line"; exit 1; }

dd if=/dev/urandom of="$dir/munge.key" bs=1024 count=1 status=none
chmod 400 "$dir/munge.key"

cat >"$dir/slurm.conf" <<EOF
# written by scripts/slurm_up.sh: a throw-away one-node cluster
ClusterName=torchrl-sd-local
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
# its own munge socket; cred_expire is also how long a requeued job waits before it may start
# again (SLURM's default, 120 s, held a requeued job about 2.5 minutes)
AuthInfo=socket=$dir/munge.socket,cred_expire=5
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
# a scheduling pass every 2 s (a requeued job starts soon after its hold ends)
SchedulerParameters=sched_interval=2,bf_interval=2
MailProg=/bin/true
# no accounting: no slurmdbd, so sacct answers "accounting storage is disabled"
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
# a job killed (time limit, requeue) gets SIGKILL 2 s after SIGTERM, not 30 s
KillWait=2
OverTimeLimit=0
# finished jobs stay visible to squeue/scontrol for 5 minutes
MinJobAge=300
$node_line NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
printf 'export SLURM_CONF=%q\n' "$dir/slurm.conf" >"$dir/env"
export SLURM_CONF="$dir/slurm.conf"

# -- 3. the daemons -----------------------------------------------------------------------------
say "directory $dir"
# on any failure from here on, stop what was started
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
trap 'status=$?; [ "$status" -eq 0 ] || "$here/slurm_down.sh" "$dir" >&2' EXIT
munged --force --socket="$dir/munge.socket" --key-file="$dir/munge.key" \
    --pid-file="$dir/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munged.seed" \
    2>>"$dir/log/munged.log" || { say "munged did not start:"; tail -n 5 "$dir/log/munged.log" >&2; exit 1; }
slurmctld -f "$SLURM_CONF" || { say "slurmctld did not start"; tail -n 20 "$dir/log/slurmctld.log" >&2; exit 1; }
slurmd -f "$SLURM_CONF" || { say "slurmd did not start"; tail -n 20 "$dir/log/slurmd.log" >&2; exit 1; }

# -- 4. wait until the node takes jobs ------------------------------------------------------------
state=
for _ in $(seq 1 120); do
    state=$(sinfo -h -n "$node" -o %T 2>/dev/null || true)
    [ "$state" = idle ] && break
    sleep 0.5
done
if [ "$state" != idle ]; then
    say "node $node is '${state:-not reachable}' after 60 s; see $dir/log/"
    tail -n 20 "$dir/log/slurmctld.log" "$dir/log/slurmd.log" >&2 || true
    exit 1
fi
say "node $node idle ($(sinfo -h -o '%c CPUs, %m MB' -n "$node")); partition debug"
say "use it with: . $dir/env    stop it with: scripts/slurm_down.sh $dir"
echo "$dir"
