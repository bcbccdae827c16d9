#!/bin/bash
# The whole 1M-frame HalfCheetah run, recipe defaults against the single-file PPO, one after the
# other in the same idle window (the sweeps' training runs paused).
cd /work/main; . .venv/bin/activate
export OMP_NUM_THREADS=1
O=docs/results/benchmarks/2026-12-25
export TORCHINDUCTOR_CACHE_DIR=/tmp/cache1m
python recipes/train.py env=halfcheetah algo=sd_ppo total_frames=4096 compile=true progress=false hydra.run.dir=/tmp/fill1m > /dev/null 2>&1
rm -rf /tmp/fill1m /tmp/bench1m
s=$(date +%s.%N); python recipes/train.py env=halfcheetah algo=sd_ppo seed=0 progress=false hydra.run.dir=/tmp/bench1m > /tmp/recipe_1m.out 2>&1; e=$(date +%s.%N)
echo "recipe 1M whole process wall s: $(echo "$e - $s" | bc)" > $O/whole_process_1m_wall.txt
cp /tmp/bench1m/summary.json $O/recipe_1m_summary.json; cp /tmp/bench1m/metrics.csv $O/recipe_1m_metrics.csv
python benchmarks/bench_evaluation.py --run-dir /tmp/bench1m > $O/bench_evaluation_run_dir_1m.txt 2>&1
s=$(date +%s.%N); python benchmarks/single_file_ppo.py --num-envs=1 --num-steps=2048 --minibatch-size=512 --total-frames=1000000 --delta=1.0 --no-clip-action --seed=0 --threads=1 --machine > $O/single_file_1m.json 2> /tmp/single_1m.err; e=$(date +%s.%N)
echo "single-file 1M whole process wall s: $(echo "$e - $s" | bc)" >> $O/whole_process_1m_wall.txt
{ date -u; uptime; } > $O/end.txt
