defaults:
  - mujoco_base
  - _self_
name: Humanoid-v5
