defaults:
  - mujoco_base
  - _self_
name: InvertedDoublePendulum-v5
