# TRPO (paper Table "Hyperparameters for TRPO and SD-TRPO"; thresholds and batch per env family).
name: trpo
family: trpo
baseline: trpo
frames_per_batch: ${env.trpo.frames_per_batch}   # N: 4000 in the table, 1024 in the release (MuJoCo)
minibatch_size: 64      # of the critic's steps
epochs: 1               # K = 1 for the actor
gamma: 0.99
lmbda: 0.97
normalize_advantage: true
max_kl: ${env.trpo.max_kl}
cg_iterations: 10
cg_damping: 0.1
line_search_steps: 10
backtrack_coeff: ${env.trpo.backtrack_coeff}   # 0.5 (release, MuJoCo/DMC), 0.8 (table, Atari)
critic_lr: 1.0e-3
critic_steps: 80        # Adam steps of the value function per iteration
max_grad_norm: null
dropout:
  rho: null
  # beyond the paper (docs/theory.md), on the per-state KL: fixed (the paper's KL_i < rho) | quantile | adaptive
  criterion: fixed
  quantile: 0.9         # criterion=quantile: the kept share of each batch (smallest trial KL)
  adaptive_target: 0.95 # criterion=adaptive: the kept fraction rho (its start) is steered toward
  critic_dropout: false
  on_empty: keep_all
early_stop_delta: null
