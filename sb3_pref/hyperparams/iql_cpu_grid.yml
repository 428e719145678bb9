# The reduced setting of the committed CPU benchmark (docs/benchmark.md), used with
# `-conf zoo/hyperparams/iql_cpu_grid.yml`. Everything not listed keeps the paper's value from iql.yml
# (300-episode scripted dataset, 500 labeled pairs, ~10k augmented pairs, z = 3.1, K = 20, 7 score / 3 reward
# models, IQL hyperparameters). Reductions, all for time on 2 shared CPU cores:
score:
  n_epochs: 50          # paper 200; the 7 exp models reach 100 % train accuracy on the 500 pairs well before 50
reward:
  n_epochs: 200         # the paper's 200, capped at the gradient steps of 200 epochs on the 500 labeled pairs:
  max_steps: 3200       # 200 epochs without augmentation, 10 on CUDA's ~10.5k pairs, so every method's reward
                        # model gets the same gradient steps (docs/analysis/mr-linear.md)
iql:
  n_timesteps: 10000    # paper 300k; ~5-7 ms per step on 1 CPU thread
  log_interval: 1000
eval:
  eval_freq: 5000       # 2 evaluations of 10 episodes during training
  eval_episodes: 10
  final_eval_episodes: 10
