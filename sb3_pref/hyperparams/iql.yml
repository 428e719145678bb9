# Hyperparameters for `python zoo/train.py --algo iql --env ENV` (and `sb3-pref train`).
#
# One entry per task; every entry starts from `default` (the paper's values: Table 7, section 5.1.3 and the
# reference facts) and changes only what the task needs, saying why. Override any value on the command line with
# `-params section.key:value` (or a bare key that exists in one section only, e.g. `n_timesteps:50000`).
#
# Sections:
#   data          how the offline dataset is made (sb3_pref.collect_dataset kwargs) unless --dataset is given
#   feedback      the labeled pairs F_l (scripted teacher unless --feedback-file is given; random pairs, or
#                 OPRL's active selection with `query: oprl`)
#   score         the score ensemble used by the augmenters (sb3_pref.RewardEnsemble kwargs)
#   augmentation  the augmenter (`method`, then its kwargs; a key the chosen method does not take is ignored)
#   reward        the reward model trained from scratch on F_refined (`model`: mr-linear | mr-exp | pt | gt)
#   iql           the policy learner (sb3_pref.IQL kwargs; rl-zoo style `n_timesteps`, `policy`, `policy_kwargs`)
#   eval          evaluation during and after training

default: &default
  data:
    source: null          # collect_dataset's default for the suite (scripted for MetaWorld, sac for DMControl)
    n_episodes: null      # collect_dataset's default size
    seed: 0               # the same dataset for every method and seed, as in the paper (section 5.1.3)
  feedback:
    n_feedback: 500       # 500 labeled pairs per task (section 5.1.3)
    segment_length: 25
    seed: 0               # the same labeled pairs for every method and seed
    teacher: {}           # sb3_pref.ScriptedTeacher kwargs (noise models); {} = the paper's scripted teacher
    query: random         # random: random training-split pairs; oprl: OPRL's active selection (Shin et al. 2023), same budget
    oprl:                 # OPRLQuerySelector kwargs, used when query is oprl (--query oprl)
      n_rounds: 5         # the budget split evenly over 5 rounds; round 0 is random
      pool_size: null     # candidates scored per round; null = 10x the round's quota
      ensemble_kwargs: null  # the disagreement ensemble; null = the score section's (7 x MR-exp, 200 epochs)
  score:                  # 7 x MR-exp score functions (Table 7)
    kind: exp
    n_members: 7
    n_epochs: 200
    learning_rate: 1.0e-3
    batch_size: 32
    precision: auto       # bf16 hidden-layer matmuls where the CPU/GPU has fast bf16, else fp32 (docs/precision.md)
  augmentation:
    method: cuda
    n_pairs: 10000        # about 10k augmented pairs
    n_candidates: 10000   # 10k random 25-step windows of training episodes
    z: 3.1                # uncertainty margin of Eq. 8
    k_max: 20             # K: k searched in [K/2, K] by silhouette score
  reward:                 # 3 x MR-linear reward functions, trained from scratch on F_refined (Table 7)
    model: mr-linear
    n_members: 3
    n_epochs: 200
    learning_rate: 1.0e-3
    batch_size: 32
    precision: auto       # as score.precision (PT: set under reward.pt, or here for every model)
    normalize: null       # the CUDA authors feed rewards in [0, 2] to IQL unscaled; "minmax" scales to [0, 1] (LiRE)
    pt: {}                # sb3_pref.PTReward kwargs when model is pt (its defaults are the paper's)
  iql:
    n_timesteps: 300000   # gradient steps (the paper: 300k; LiRE: 250k)
    policy: MlpPolicy
    policy_kwargs: "dict(net_arch=[256, 256])"
    learning_rate: 3.0e-4
    batch_size: 256
    gamma: 0.99
    tau: 0.005            # the reference code's 0.005 (Table 7 prints 0.05)
    beta: 3.0             # temperature
    expectile: 0.7
    precision: auto       # the fused update's hidden-layer matmuls in bf16 where fast (docs/precision.md)
    log_interval: 1000    # gradient steps between progress.csv rows
  eval:
    eval_freq: 5000       # gradient steps between evaluations (LiRE)
    eval_episodes: 50     # LiRE evaluates 50 episodes
    final_eval_episodes: 50
    n_eval_envs: auto     # worker processes stepping the eval envs (--n-eval-envs); auto: 2 on MetaWorld/DMControl
                          # with >= 2 CPUs, 1 (in-process) otherwise; results do not depend on it (docs/zoo.md#evaluation)

# ---- MetaWorld (500-step episodes; success = success at any step). The paper's values apply unchanged.
box-close:
  <<: *default
button-press-topdown:
  <<: *default
button-press-topdown-wall:
  <<: *default
dial-turn:
  <<: *default
sweep:
  <<: *default
sweep-into:
  <<: *default
drawer-open:
  <<: *default
lever-pull:
  <<: *default

# ---- DMControl (1000-step episodes, no success signal: the paper reports returns).
# The teacher's tie threshold is scaled by 0.1 for DMControl datasets automatically (LiRE), so feedback is unchanged.
# Evaluation uses 10 episodes: a 1000-step episode costs twice a MetaWorld one and returns vary less than success.
hopper-hop:
  <<: *default
  eval:
    eval_freq: 5000
    eval_episodes: 10
    final_eval_episodes: 10
walker-walk:
  <<: *default
  eval:
    eval_freq: 5000
    eval_episodes: 10
    final_eval_episodes: 10
humanoid-walk:
  <<: *default
  eval:
    eval_freq: 5000
    eval_episodes: 10
    final_eval_episodes: 10

# ---- point-reach (sb3_pref.envs.point: a 2-D point reaching a goal in at most 50 steps): the first run, not a
# benchmark task. `sb3-pref train --algo iql --env point-reach` from an empty folder finishes in about a minute
# on 2 CPU cores (docs/zoo.md): a small scripted dataset instead of the 100k-step SAC buffer of a non-MetaWorld
# task (which would take an hour), and budgets sized to the task.
point-reach:
  <<: *default
  data:
    source: scripted      # the point's scripted expert mixed with novice behaviour (collect_dataset), in seconds
    n_episodes: 200       # 10k transitions; ~80 % of the episodes reach the goal
    # Episodes run on past the goal, as MetaWorld's do: the learned rewards are positive ([0, 2]), so data whose
    # episodes end at the goal would teach IQL to stay away from it (evaluation still stops at the goal).
    env_kwargs: {terminate_on_success: false}
  feedback:
    n_feedback: 100
    segment_length: 10
  score:
    n_members: 3
    n_epochs: 30
  augmentation:
    n_pairs: 500
    n_candidates: 1000
    k_max: 10
  reward:
    n_epochs: 20
  iql:
    n_timesteps: 5000
    policy_kwargs: "dict(net_arch=[64, 64])"   # a 4-D observation needs no 256-unit layers
    log_interval: 500
  eval:
    eval_freq: 1000
    eval_episodes: 10
    final_eval_episodes: 20
