defaults:
  - /env_family@_here_: mujoco
  - _self_
name: Hopper-v5
