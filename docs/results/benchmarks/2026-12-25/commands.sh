#!/bin/bash
# The idle-window benchmarks of 2026-12-25 (docs/performance.md, sections 0 and 3): the training
# runs of the sweeps paused (SIGSTOP) for the window; outputs written beside this file.
cd /work/main; . .venv/bin/activate
export OMP_NUM_THREADS=1
O=docs/results/benchmarks/2026-12-25
git rev-parse --short HEAD > $O/commit.txt
{ date -u; uptime; } > $O/start.txt
python benchmarks/bench_loss.py --step --repeats 30 > $O/bench_loss.txt 2> /tmp/bench_loss.err
python benchmarks/bench_process.py --frames 102400 --repeats 3 > $O/bench_process_102400.txt 2> /tmp/bench_process.err
{ date -u; uptime; } > $O/end.txt
