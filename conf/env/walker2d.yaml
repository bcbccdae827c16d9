defaults:
  - /env_family@_here_: mujoco
  - _self_
name: Walker2d-v5
