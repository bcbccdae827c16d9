# A SLURM preset over the submitit launcher; one job per run, one CPU each.
#   python recipes/train.py -m hydra/launcher=slurm hydra.launcher.partition=<partition> seed=0,1,2
# (plain hydra/launcher=submitit_slurm works too, with submitit's defaults.)
defaults:
  - submitit_slurm

timeout_min: 720
cpus_per_task: 1
mem_gb: 4
tasks_per_node: 1
array_parallelism: 256
# a job that times out or is preempted is requeued and resumes from its last checkpoint
max_num_timeout: 5
