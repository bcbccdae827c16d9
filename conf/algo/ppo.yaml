# PPO (paper Table "Hyperparameters for PPO and SD-PPO").
name: ppo
family: ppo             # the loss and update rule: ppo | espo | trpo
baseline: ppo           # the algorithm an SD- variant is reported against
frames_per_batch: 2048  # N
minibatch_size: 512     # L (the release forces 4 minibatches of 512)
epochs: 10              # K
gamma: 0.99
lmbda: 0.95
lr: 3.0e-4
lr_decay: linear        # linear | none
adam_eps: 1.0e-5
max_grad_norm: 0.5
clip_epsilon: 0.2
critic_coeff: 0.5
entropy_coeff: 0.0
normalize_advantage: true
dropout:
  delta: null           # null: no sample dropout
  side: both            # both | left (LSD) | right (RSD)
  # beyond the paper (docs/theory.md): fixed (the paper's |r-1| < delta) | quantile | variance | adaptive
  criterion: fixed
  quantile: 0.9         # criterion=quantile: the kept share of each minibatch
  variance_target: 1.0  # criterion=variance: the largest variance of r*A kept (A standardised)
  adaptive_target: 0.95 # criterion=adaptive: the kept fraction delta (its start) is steered toward
  critic_dropout: true
  on_empty: keep_all    # keep_all (the release) | skip
early_stop_delta: null  # ESPO's delta_es
