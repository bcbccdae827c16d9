# ESPO with the paper table's minibatch of 64 (the baseline of sd_espo_mb).
defaults:
  - espo
  - _self_
name: espo_mb
baseline: espo_mb
minibatch_size: 64
