# Settings shared by the Gymnasium MuJoCo tasks (conf/env/*.yaml take them as defaults).
family: mujoco
num_envs: 1
total_frames: 1000000
eval_interval_frames: 100000
sd_ppo_delta: 1.0
trpo:
  frames_per_batch: 1024   # the release's MuJoCo batch
  max_kl: 0.01             # the release's MuJoCo default
  rho: 0.01                # rho = max_kl in the release
  backtrack_coeff: 0.5     # the release halves the step
