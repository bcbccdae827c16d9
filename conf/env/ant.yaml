defaults:
  - mujoco_base
  - _self_
name: Ant-v5
