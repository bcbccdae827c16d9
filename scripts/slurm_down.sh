#!/usr/bin/env bash
# Stop a cluster started by scripts/slurm_up.sh: cancel its jobs, then end slurmd, slurmctld and
# munged by the process ids in their pid files (nothing else is signalled).
#
#   scripts/slurm_down.sh [DIR]     # DIR: the directory slurm_up.sh printed; default: that of
#                                   # $SLURM_CONF
# Add --rm to remove the directory afterwards (its logs are lost).
set -uo pipefail

say() { printf 'slurm_down: %s\n' "$*" >&2; }

remove=0
dir=
for arg in "$@"; do
    case $arg in
    --rm) remove=1 ;;
    *) dir=$arg ;;
    esac
done
if [ -z "$dir" ]; then
    [ -n "${SLURM_CONF:-}" ] || { say "no directory given and SLURM_CONF is not set"; exit 1; }
    dir=$(dirname "$SLURM_CONF")
fi
[ -f "$dir/slurm.conf" ] || { say "$dir has no slurm.conf: not a slurm_up.sh cluster"; exit 1; }
export PATH="$PATH:/usr/sbin"
export SLURM_CONF="$dir/slurm.conf"

# running jobs first, so that no job step outlives the daemons
if [ -f "$dir/slurmctld.pid" ] && kill -0 "$(cat "$dir/slurmctld.pid")" 2>/dev/null; then
    jobs=$(squeue -h -o %i 2>/dev/null || true)
    if [ -n "$jobs" ]; then
        # shellcheck disable=SC2086
        scancel $jobs 2>/dev/null || true
        for _ in $(seq 1 20); do
            [ -z "$(squeue -h -o %i 2>/dev/null)" ] && break
            sleep 0.5
        done
    fi
fi

stop() { # name: TERM, then KILL after 10 s
    local pidfile="$dir/$1.pid" pid
    [ -f "$pidfile" ] || return 0
    pid=$(cat "$pidfile")
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
        kill -TERM "$pid" 2>/dev/null || true
        for _ in $(seq 1 40); do
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.25
        done
        if kill -0 "$pid" 2>/dev/null; then
            say "$1 ($pid) still running after 10 s: SIGKILL"
            kill -KILL "$pid" 2>/dev/null || true
        fi
        say "stopped $1 ($pid)"
    fi
    rm -f "$pidfile"
}
stop slurmd
stop slurmctld
stop munged

if [ "$remove" -eq 1 ]; then
    rm -rf "$dir"
    say "removed $dir"
fi
