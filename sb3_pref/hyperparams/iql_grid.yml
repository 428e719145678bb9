# The benchmark grid (docs/benchmark.md): the paper's settings with three cuts, for 2 CPU cores
# (`-conf iql_grid`). Everything not listed keeps iql.yml's value
# (300-episode scripted dataset, 500 labeled pairs, ~10k augmented pairs, z = 3.1, K = 20, 7 score models with
# 200 epochs, 3 reward models, IQL hyperparameters).
reward:
  n_epochs: 200         # the paper's 200 epochs, capped at the gradient steps of 200 epochs on the 500 labeled
  max_steps: 3200       # pairs: 10 epochs on CUDA's ~10.5k pairs (docs/analysis/cut3.md)
iql:
  n_timesteps: 50000    # paper 300k, for the cost: GT's curve is flat from 20k on box-close but still rises to
                        # ~60-100k on dial-turn and sweep-into (docs/analysis/iql-budget.md)
  log_interval: 5000
eval:
  eval_freq: 10000      # LiRE: 50 episodes every 5k steps; here 10 every 10k for the curves, 50 at the end
  eval_episodes: 10
  final_eval_episodes: 50
