# Ablation: left-side dropout only (drops ratios below 1 - delta).
defaults:
  - sd_espo
  - _self_
name: lsd_espo
dropout:
  side: left
