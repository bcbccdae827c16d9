defaults:
  - mujoco_base
  - _self_
name: HalfCheetah-v5
