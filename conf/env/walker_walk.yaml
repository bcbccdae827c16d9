defaults:
  - dmc_base
  - _self_
name: walker-walk
