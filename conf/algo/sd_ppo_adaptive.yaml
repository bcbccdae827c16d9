# SD-PPO with the adaptive criterion (beyond the paper): delta starts at the paper's
# value and is steered, minibatch by minibatch, toward keeping algo.dropout.adaptive_target (0.95).
defaults:
  - sd_ppo
  - _self_
name: sd_ppo_adaptive
dropout:
  criterion: adaptive
