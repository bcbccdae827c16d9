# SD-ESPO as in the paper's table and text: minibatch 64, critic dropout on.
defaults:
  - espo_mb
  - _self_
name: sd_espo_mb
baseline: espo_mb
dropout:
  delta: 0.25
  critic_dropout: true
