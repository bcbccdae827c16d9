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
  critic_dropout: true
  on_empty: keep_all    # keep_all (the release) | skip
early_stop_delta: null  # ESPO's delta_es
