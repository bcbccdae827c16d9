# SD-TRPO with the KL dropout applied (the release computed it but never used it).
defaults:
  - trpo
  - _self_
name: sd_trpo
dropout:
  rho: ${env.trpo.rho}
