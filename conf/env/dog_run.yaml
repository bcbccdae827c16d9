defaults:
  - dmc_base
  - _self_
name: dog-run
