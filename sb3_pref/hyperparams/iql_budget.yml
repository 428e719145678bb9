# The ground-truth reward's learning curve up to the paper's 300k IQL steps, to choose the grid's budget
# (`-conf iql_budget`; docs/analysis/iql-budget.md). Everything not listed keeps iql.yml's value.
# Evaluation is thinner than LiRE's 50 episodes every 5k steps, for time on 2 CPU cores: 25 episodes every 10k
# steps, 50 at the end.
iql:
  n_timesteps: 300000
  log_interval: 10000
eval:
  eval_freq: 10000
  eval_episodes: 25
  final_eval_episodes: 50
