defaults:
  - mujoco_base
  - _self_
name: Walker2d-v5
