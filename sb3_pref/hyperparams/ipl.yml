# Hyperparameters for `python zoo/train.py --algo ipl --env ENV` (and `sb3-pref train --algo ipl`).
#
# IPL (Hejna & Sadigh 2024) learns from the preference pairs directly (no reward model): the pipeline runs up to the augmentation and
# hands F_refined (F_l, plus F_aug when `augmentation.method` is not none) to IPL(preferences=..., dataset=...).
# The data, feedback, score and augmentation sections mean what they mean in iql.yml; `ipl` holds IPL's own
# arguments (its defaults follow the original paper, see docs/methods.md) plus the rl-zoo keys `n_timesteps`,
# `policy`, `policy_kwargs` and `log_interval`.

default: &default
  data:
    source: null
    n_episodes: null
    seed: 0
  feedback:
    n_feedback: 500
    segment_length: 25
    seed: 0
    teacher: {}
    query: random         # or oprl (--query oprl): OPRL's active selection, as in iql.yml
    oprl: {n_rounds: 5, pool_size: null, ensemble_kwargs: null}
  score:
    kind: exp
    n_members: 7
    n_epochs: 200
    learning_rate: 1.0e-3
    batch_size: 32
    precision: auto       # bf16 hidden-layer matmuls where the CPU/GPU has fast bf16, else fp32 (docs/precision.md)
  augmentation:
    method: none          # the paper's IPL (Hejna & Sadigh 2024) row uses the 500 labeled pairs only; `--augment cuda` for Fig. 4b
    n_pairs: 10000
    n_candidates: 10000
    z: 3.1
    k_max: 20
  ipl:
    precision: auto
    n_timesteps: 300000
    policy: MlpPolicy
    policy_kwargs: "dict(net_arch=[256, 256])"
    log_interval: 1000
  eval:
    eval_freq: 5000
    eval_episodes: 50
    final_eval_episodes: 50
    n_eval_envs: auto     # worker processes stepping the eval envs (--n-eval-envs); auto: 2 on MetaWorld/DMControl
                          # with >= 2 CPUs, 1 (in-process) otherwise; results do not depend on it (docs/zoo.md#evaluation)

# ---- MetaWorld: the defaults apply unchanged.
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

# ---- DMControl: 10 evaluation episodes (1000-step episodes), as in iql.yml.
hopper-hop:
  <<: *default
  eval: {eval_freq: 5000, eval_episodes: 10, final_eval_episodes: 10}
walker-walk:
  <<: *default
  eval: {eval_freq: 5000, eval_episodes: 10, final_eval_episodes: 10}
humanoid-walk:
  <<: *default
  eval: {eval_freq: 5000, eval_episodes: 10, final_eval_episodes: 10}
