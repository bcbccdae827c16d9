# torchrl_sd training configuration. `python recipes/train.py` trains SD-PPO on HalfCheetah-v5
# with the paper's settings; every value the paper sets lives in algo/ and env/.
defaults:
  - algo: sd_ppo
  - env: halfcheetah
  - logger: csv
  - _self_

seed: 0
device: auto            # cpu | cuda | auto (cuda when available)
total_frames: ${env.total_frames}
num_envs: ${env.num_envs}
threads: 1              # torch threads per run; a sweep on 2 cores wants 1 per job
compile: auto           # true: one torch.compile graph per minibatch step (same algorithm, faster once compiled); auto: only for runs of enough minibatch steps to repay compiling (docs/performance.md)
collector: fast         # fast (torchrl_sd.training.collectors.SimulatorCollector) | torchrl (TorchRL's Collector): same batches
dropout_mask: loss      # loss (the loss computes it on each minibatch) | buffer (the replay buffer's SampleDropoutTransform writes it as the minibatch is sampled; PPO and ESPO with dropout): same metrics
progress: true          # tqdm progress bar (frames, frames/s, recent return)

diagnostics:
  after_step: false     # also log the ratio range and deviation after each step (*_after columns; one more policy forward per step)

eval:
  interval_frames: ${env.eval_interval_frames}   # 0 disables evaluation
  episodes: 5
  max_steps: 1000

checkpoint:
  interval_iterations: 10
resume: true            # a run directory with a checkpoint continues from it

hydra:
  callbacks:
    # a run directory that cannot be written is one error: line, not Hydra's traceback
    run_dir_check:
      _target_: torchrl_sd.training.run_dir_check.RunDirCheckCallback
    # a SLURM sweep on a cluster without job accounting polls squeue, not sacct (torchrl_sd/training/slurm.py)
    slurm_accounting:
      _target_: torchrl_sd.training.slurm.SlurmAccountingCallback
    # from submitit's requeue signal on, a SLURM job ignores SIGTERM, so that the requeue's scontrol outlives it (same file)
    slurm_requeue:
      _target_: torchrl_sd.training.slurm.SlurmRequeueCallback
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [progress, threads, resume, compile]
  run:
    dir: runs/${slug:${env.name}}/${algo.name}/seed_${seed}
  sweep:
    # deterministic, so that the same sweep command resumes its runs
    dir: multirun
    subdir: ${sweep_subdir:${hydra.job.override_dirname}}
