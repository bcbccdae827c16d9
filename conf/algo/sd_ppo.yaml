# SD-PPO: PPO with the two-sided ratio dropout; delta is 1.0 on MuJoCo, 0.5 on DMC and Atari.
defaults:
  - ppo
  - _self_
name: sd_ppo
dropout:
  delta: ${env.sd_ppo_delta}
