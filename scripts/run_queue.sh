#!/usr/bin/env bash
# Run a queue of training runs on one machine, a few at a time, each archived as a run record when
# it finishes: the way the 1M-frame sweep of docs/results/main1m/ is run on a 2-core machine.
#
#   scripts/run_queue.sh QUEUE CHECKOUT RUNS RECORDS [JOBS]
#
# QUEUE: a file of lines "SEED ENV ALGO [OVERRIDE...]" (Hydra overrides of recipes/train.py), run
# in order. A line whose ALGO is single_file_ppo runs benchmarks/single_file_ppo.py instead, with
# the line's further words as its arguments (plus --seed, --threads 1 and --run-dir). CHECKOUT:
# the git checkout whose recipes/train.py and torchrl_sd run (a fixed commit, so that the whole
# sweep runs one code). RUNS: where the run directories go
# (RUNS/ENV/ALGO/seed_SEED). RECORDS: where each finished run's record is written
# (RECORDS/ENV/ALGO/seed_SEED.run.json.gz, by `recipes/report.py archive`). JOBS: runs at a time
# (default 2), each with one torch thread, at the lowest CPU priority.
#
# A run whose directory already has a summary.json, or whose record is in RECORDS (a sweep going
# on on another machine), is skipped; an unfinished one resumes from its checkpoint (the recipe's
# resume=true). Touch RUNS/STOP to start no further run: those running
# finish. Every run appends "date rc ENV ALGO seed wall" to RUNS/done.txt; its output goes to
# RUNS/logs/. The python is the one on PATH (activate the environment first).
set -euo pipefail

if [ $# -lt 4 ]; then
    sed -n '2,20p' "$0" >&2
    exit 2
fi
queue=$(realpath "$1")
checkout=$(realpath "$2")
mkdir -p "$3" "$4"
runs=$(realpath "$3")
records=$(realpath "$4")
jobs=${5:-2}
for path in "$queue" "$checkout/recipes/train.py"; do
    [ -e "$path" ] || { echo "run_queue: $path does not exist" >&2; exit 2; }
done
mkdir -p "$runs/logs"

run_one() {
    local seed=$1 env=$2 algo=$3
    shift 3
    local dir="$runs/$env/$algo/seed_$seed"
    [ -e "$runs/STOP" ] && return 0
    [ -f "$dir/summary.json" ] && return 0
    [ -f "$records/$env/$algo/seed_$seed.run.json.gz" ] && return 0
    local start rc=0
    start=$(date +%s)
    local command=(recipes/train.py "seed=$seed" "env=$env" "algo=$algo" progress=false
        "hydra.run.dir=$dir" "$@")
    if [ "$algo" = single_file_ppo ]; then
        command=(benchmarks/single_file_ppo.py "$@" --seed "$seed" --threads 1 --run-dir "$dir")
    fi
    (
        cd "$checkout"
        OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH="$checkout" nice -n 19 python "${command[@]}"
    ) >"$runs/logs/${env}_${algo}_$seed.log" 2>&1 || rc=$?
    echo "$(date -Is) rc=$rc $env $algo seed=$seed wall=$(($(date +%s) - start))s" >>"$runs/done.txt"
    if [ -f "$dir/summary.json" ]; then
        (cd "$checkout" && PYTHONPATH="$checkout" OMP_NUM_THREADS=1 python recipes/report.py \
            archive "$dir" --to "$records/$env/$algo") >>"$runs/logs/archive.log" 2>&1 || true
    fi
}
export -f run_one
export runs records checkout

grep -v '^[[:space:]]*\(#\|$\)' "$queue" | xargs -P "$jobs" -L 1 bash -c 'run_one "$@"' run_one
