# The reduced CPU setting for the whole grid, every algorithm (docs/methods.md, "Benchmark rows"): pass it with
# `-conf zoo/hyperparams/cpu_grid.yml` to zoo/train.py (--algo iql, ipl or dppo) or to zoo/benchmark.py's
# --train-args. Each run reads the shared sections and its own algorithm's section; the others are ignored.
# The IQL values are those of iql_cpu_grid.yml (the committed MR-linear / CUDA / confidence / GT grid), so runs of the
# two files compare. Everything not listed keeps the paper's value from <algo>.yml (500 labeled pairs, ~10k augmented
# pairs, z = 3.1, K = 20, 7 score / 3 reward models, OPRL's 5 rounds). Reductions, all for time on 2 shared CPU cores:
score:
  n_epochs: 50          # paper 200 (as iql_cpu_grid.yml); OPRL's disagreement ensembles use these settings too
reward:
  n_epochs: 200         # the paper's 200, capped at the gradient steps of 200 epochs on the 500 labeled pairs:
  max_steps: 3200       # 200 epochs without augmentation, 10 on CUDA's ~10.5k pairs, so every method's reward
                        # model gets the same gradient steps (docs/analysis/mr-linear.md)
  pt:                   # PT: paper 3 layers, embedding 256, 200 epochs (~125 s per epoch on 500 pairs on our CPUs)
    n_layers: 1
    embed_dim: 64
    pref_attn_dim: 64
    n_epochs: 200       # capped like the MR models: the updates of 200 epochs on the 500 labeled pairs, 10 epochs
    max_steps: 3200     # on CUDA's ~10.5k pairs (docs/analysis/pt-cuda.md)
iql:
  n_timesteps: 10000    # paper 300k (as iql_cpu_grid.yml)
  log_interval: 1000
ipl:
  n_timesteps: 10000    # the same gradient-step budget as IQL (paper setting 300k)
  log_interval: 1000
dppo:
  n_timesteps: 10000    # the same gradient-step budget as IQL (paper setting 300k)
  predictor_epochs: 50  # paper setting 200, as the score ensemble
  log_interval: 1000
eval:
  eval_freq: 5000       # 2 evaluations of 10 episodes during training (as iql_cpu_grid.yml)
  eval_episodes: 10
  final_eval_episodes: 10
