# SD-PPO with the quantile criterion (beyond the paper): each minibatch keeps its
# algo.dropout.quantile (0.9) least deviating samples, whatever the ratios' scale.
defaults:
  - sd_ppo
  - _self_
name: sd_ppo_quantile
dropout:
  criterion: quantile
