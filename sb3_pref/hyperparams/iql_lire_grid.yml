# The LiRE-style grid (docs/benchmark.md#the-lire-style-grid, issue 36): the paper's question on the paper's kind
# of data. With `-conf iql_lire_grid` and `--dataset-dir DIR`, DIR holding each task's LiRE-style SAC buffer as
# <task>.npz (`sb3-pref collect --env TASK --lire --out DIR/TASK.npz`: the first q x 100k transitions of one SAC
# run on the ground-truth reward). Everything not listed keeps iql.yml's value (500 labeled pairs, segment 25,
# ~10k augmented pairs, z = 3.1, K = 20, 7 score models with 200 epochs, 3 reward models, IQL hyperparameters).
feedback:
  seed: 0               # the pair set: the same 500 pairs for every method and seed; the label-draw check reruns
                        # two tasks with -params feedback.seed:1 and feedback.seed:2
# fp32 everywhere (precision auto would take bf16 on an AMX or AVX-512 BF16 machine: a grid longer than one session
# may meet several CPU kinds), and the hand-fused reward step (reward/fused.py, held to the autograd step by
# tests/test_gemm_routes.py; the same losses and gradients to fp32 rounding, 1.5-1.8x faster on one thread)
score:
  precision: fp32
  update: fused
reward:
  n_epochs: 200         # the current grid's cap (iql_grid.yml): 200 epochs, at most the gradient steps of 200
  max_steps: 3200       # epochs on the 500 labeled pairs (10 epochs on CUDA's ~10.5k pairs; docs/analysis/cut3.md)
  precision: fp32
  update: fused
iql:
  precision: fp32
  n_timesteps: 50000    # paper 300k; the scripted grid's 50k
  log_interval: 5000
eval:
  eval_freq: 10000      # 10 episodes every 10k steps for the curves, 50 at the end
  eval_episodes: 10
  final_eval_episodes: 50
  seed_scheme: disjoint # run seed s evaluates start states s * 100000 + 1000 + i (training) and + 2000 + i (final):
                        # no start state shared between seeds, the same for every method of one seed
