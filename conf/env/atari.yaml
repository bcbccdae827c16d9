# Any ALE game by name: env=atari env.game=Breakout. The paper's 49 games are listed in
# docs/training.md; scores are reported raw and human-normalised.
family: atari
game: Pong
name: ALE/${env.game}-v5
num_envs: 8
total_frames: 10000000
eval_interval_frames: 500000
sd_ppo_delta: 0.5
trpo:
  frames_per_batch: 4000   # the table's
  max_kl: 0.001            # the table's
  rho: 0.001
  backtrack_coeff: 0.8     # the table's
