# SD-PPO with the variance-targeted criterion (beyond the paper): the fewest, most
# deviating samples are dropped until the variance of r*A is within algo.dropout.variance_target (1.0).
defaults:
  - sd_ppo
  - _self_
name: sd_ppo_variance
dropout:
  criterion: variance
