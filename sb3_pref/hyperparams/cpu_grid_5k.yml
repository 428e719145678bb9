# The setting of the committed grid of the other methods (docs/methods.md, "Benchmark rows on CPU"): cpu_grid.yml with half its
# gradient steps (DPPO a fifth), so that 10 methods x 2 tasks x 3 seeds fit in about 2.5 hours on 2 shared CPU cores. Pass it with
# `-conf zoo/hyperparams/cpu_grid_5k.yml`. Everything not listed keeps the paper's value from <algo>.yml (500
# labeled pairs, ~10k augmented pairs, z = 3.1, K = 20, 7 score / 3 reward models, OPRL's 5 rounds).
# Reductions, all for time:
score:
  n_epochs: 50          # paper 200 (as cpu_grid.yml; the score ensembles and CUDA pairs come from the same cache)
reward:
  n_epochs: 200         # the paper's 200, capped at the gradient steps of 200 epochs on the 500 labeled pairs:
  max_steps: 3200       # 200 epochs without augmentation, 10 on CUDA's ~10.5k pairs, so every method's reward
                        # model gets the same gradient steps (docs/analysis/mr-linear.md)
  pt:                   # PT: paper 3 layers, embedding 256, 200 epochs
    n_layers: 1
    embed_dim: 64
    pref_attn_dim: 64
    n_epochs: 200       # capped like the MR models: the updates of 200 epochs on the 500 labeled pairs, 10 epochs
    max_steps: 3200     # on CUDA's ~10.5k pairs (docs/analysis/pt-cuda.md)
iql:
  n_timesteps: 5000     # paper 300k; cpu_grid.yml 10k
  log_interval: 1000
ipl:
  n_timesteps: 5000     # the same gradient-step budget as IQL
  log_interval: 1000
dppo:
  n_timesteps: 2000     # for time: a DPPO step takes ~15x an IQL step on CPU (256 windows x 25 steps through
                        # the actor); 2k steps still show it 10x the state-action rows IQL's 5k steps do
  predictor_epochs: 10  # paper setting 200; 10 as the reward models here (the predictor takes the reward model's place)
  log_interval: 1000
eval:
  eval_freq: 2500       # 2 evaluations of 10 episodes during training
  eval_episodes: 10
  final_eval_episodes: 10
