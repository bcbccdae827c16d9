defaults:
  - mujoco_base
  - _self_
name: HumanoidStandup-v5
