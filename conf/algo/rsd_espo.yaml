# Ablation: right-side dropout only (drops ratios above 1 + delta).
defaults:
  - sd_espo
  - _self_
name: rsd_espo
dropout:
  side: right
