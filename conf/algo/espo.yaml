# ESPO (paper Table "Hyperparameters for ESPO and SD-ESPO"), full-batch steps as in the release.
defaults:
  - ppo
  - _self_
name: espo
family: espo
baseline: espo
minibatch_size: 2048    # the release steps on the whole batch; see espo_mb for the table's 64
early_stop_delta: 0.25  # delta_es
