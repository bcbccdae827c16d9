# SD-ESPO as in the authors' release: full-batch steps, no critic dropout.
defaults:
  - espo
  - _self_
name: sd_espo
dropout:
  delta: 0.25
  critic_dropout: false
