"""Policy evaluation with the paper's protocol: an episode succeeds if ``info["is_success"]`` is true at any step.

Episodes run side by side: every time step, one ``model.predict`` call gives the actions of all live episodes of a
process. With ``n_envs=1`` that is this process; with ``n_envs`` worker processes each worker plays a share of the
episodes with its own copy of the model, independently of the others (or, for a model that cannot be copied, the
workers step their envs in lockstep while this process predicts, one message per worker per time step). Episode
``i`` is reset with its own seed (``seed + i``), so which env slot or process plays it, and which episodes run
beside it, does not change its result: the batched and the one-at-a-time paths give identical
successes, returns and lengths for a deterministic policy (``predict(deterministic=True)`` of this package's
policies computes every row with arithmetic that does not depend on the batch).

Several episodes at once need several env instances. ``evaluate`` takes

- an env made by ``sb3_pref.make_env`` (it records its arguments: copies are made the same way), or a
  ``LearnedRewardWrapper`` around one (copies share its reward model and normalisation constants and never relabel
  its dataset);
- a zero-argument callable that returns a new env (pickled with cloudpickle for worker processes);
- any other ``gym.Env``: it cannot be copied, so its episodes run one at a time in it (same seeds, same results).

A copy of a MetaWorld env takes about a second to build (MetaWorld samples its 50 MT1 tasks), so code that evaluates
repeatedly keeps an ``Evaluator`` (its env copies and worker processes live until ``close()``), as
``BatchedEvalCallback`` does during training. ``Evaluator.submit`` starts an evaluation of a snapshot of the model in
the workers and returns at once (``PendingEvaluation.result()`` collects it), so training goes on meanwhile.

This module imports neither torch nor Stable-Baselines3 at import time, so worker processes start quickly;
``BatchedEvalCallback`` (an SB3 callback) is created on first access.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_pref.evaluation.evaluator import SLOTS_PER_PROCESS, Evaluator, PendingEvaluation, default_n_envs, evaluate
from sb3_pref.evaluation.workers import PROGRESS_INTERVAL_S, START_METHODS, WORKER_MODES, env_recipe, episode_seeds

__all__ = [
    "PROGRESS_INTERVAL_S", "SLOTS_PER_PROCESS", "START_METHODS", "WORKER_MODES", "BatchedEvalCallback", "Evaluator",
    "PendingEvaluation", "default_n_envs", "env_recipe", "episode_seeds", "evaluate",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name == "BatchedEvalCallback":  # its module imports SB3 (and torch); worker processes never need it
        value = importlib.import_module("sb3_pref.evaluation.callback").BatchedEvalCallback
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
