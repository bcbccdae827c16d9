defaults:
  - /env_family@_here_: dmc
  - _self_
name: dog-stand
