"""The zoo: rl-baselines3-zoo-style training (``sb3_pref.zoo_cli``), hyperparameter search (``optimize``)."""
