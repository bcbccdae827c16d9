defaults:
  - mujoco_base
  - _self_
name: Hopper-v5
