#!/usr/bin/env bash
# Carry unfinished runs to another machine, so that they resume there instead of starting again.
#
#   scripts/carry_runs.sh pack RUNS ARCHIVE     # every unfinished run under RUNS into ARCHIVE (.tar.gz)
#   scripts/carry_runs.sh unpack ARCHIVE RUNS   # put them back under RUNS
#
# An unfinished run is a run directory (config.yaml) with a checkpoint (checkpoints/last.pt) and
# no summary.json. Packed: its config, Hydra's copy, metrics.csv and the checkpoint, with their
# paths below RUNS. The recipe's resume=true (the default) continues such a run from its
# checkpoint when the same command runs again, as scripts/run_queue.sh does; the metrics rows
# after the checkpoint are dropped and rewritten, so the run ends as an uninterrupted one would.
# Prints what it packed or unpacked; packing nothing removes ARCHIVE and says so.
set -euo pipefail

usage() {
    sed -n '2,12p' "$0" >&2
    exit 2
}

[ $# -eq 3 ] || usage
case "$1" in
pack)
    runs=$2 archive=$3
    [ -d "$runs" ] || { echo "carry_runs: $runs is not a directory" >&2; exit 2; }
    files=()
    while IFS= read -r checkpoint; do
        dir=$(dirname "$(dirname "$checkpoint")")
        [ -f "$dir/config.yaml" ] && [ ! -f "$dir/summary.json" ] || continue
        rel=${dir#"$runs"/}
        for name in config.yaml metrics.csv checkpoints/last.pt .hydra; do
            [ -e "$dir/$name" ] && files+=("$rel/$name")
        done
        echo "carry_runs: packed $rel"
    done < <(find "$runs" -path '*/checkpoints/last.pt' | sort)
    if [ ${#files[@]} -eq 0 ]; then
        rm -f "$archive"
        echo "carry_runs: no unfinished run under $runs"
        exit 0
    fi
    mkdir -p "$(dirname "$archive")"
    tar -czf "$archive" -C "$runs" "${files[@]}"
    ;;
unpack)
    archive=$2 runs=$3
    [ -f "$archive" ] || { echo "carry_runs: $archive does not exist" >&2; exit 2; }
    mkdir -p "$runs"
    tar -xzf "$archive" -C "$runs"
    tar -tzf "$archive" | sed -n 's|/config.yaml$||p' | sed 's|^|carry_runs: unpacked |'
    ;;
*)
    usage
    ;;
esac
