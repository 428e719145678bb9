"""The zoo: rl-baselines3-zoo-style training (``experiment``: the ``Experiment`` phases; ``config``, ``hyperparams``,
``run_folder``), hyperparameter search (``optimize``), ``enjoy``, the benchmark (``benchmark``, ``results``, ``plots``,
``stats``, ``paper``)."""
