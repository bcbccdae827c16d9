# Settings shared by the DeepMind Control Suite tasks (conf/env/*.yaml take them as defaults); a task's name is domain-task.
family: dmc
num_envs: 1
total_frames: 1000000
eval_interval_frames: 100000
sd_ppo_delta: 0.5
trpo:
  frames_per_batch: 1024
  max_kl: 0.01
  rho: 0.01
  backtrack_coeff: 0.5
