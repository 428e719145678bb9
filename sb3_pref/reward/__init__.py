"""Reward stage: MR reward ensembles, the Preference Transformer, relabeling and reward diagnostics.

``REWARD_MODELS`` names every reward model the pipeline can train on F_refined, with its default arguments (the
paper's Table 7). ``"gt"`` (the ground-truth reward) is not a model: the pipeline handles it by name
(``REWARD_CHOICES``).
"""

from __future__ import annotations

from typing import Any

from sb3_pref.registry import Registry
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.pt import PTReward
from sb3_pref.reward.relabel import pearson, relabel

GROUND_TRUTH = "gt"
REWARD_MODELS: Registry[type] = Registry("reward model")
REWARD_MODELS.register("mr-linear", RewardEnsemble, defaults={"kind": "linear", "n_members": 3, "n_epochs": 200})
REWARD_MODELS.register("mr-exp", RewardEnsemble, defaults={"kind": "exp", "n_members": 3, "n_epochs": 200})
REWARD_MODELS.register("pt", PTReward, defaults={})


def register_reward_model(
    name: str, cls: type | None = None, *, defaults: dict[str, Any] | None = None, replace: bool = False
) -> Any:
    """Register a reward-model class under ``name`` (also a class decorator), with default constructor arguments.

    The class is scikit-learn style: ``cls(**kwargs).fit(preferences)`` returns the fitted model, which has
    ``predict(observations, actions)`` (per-step rewards), ``save(path)`` and a classmethod ``load(path)``.
    """
    if cls is None:
        return lambda c: register_reward_model(name, c, defaults=defaults, replace=replace)
    missing = [m for m in ("fit", "predict", "save", "load") if not hasattr(cls, m)]
    if missing:
        raise TypeError(f"register_reward_model({name!r}): {cls!r} lacks {', '.join(missing)}")
    if name == GROUND_TRUTH:
        raise ValueError(f"{GROUND_TRUTH!r} is reserved for the ground-truth reward")
    REWARD_MODELS.register(name, cls, replace=replace, defaults=dict(defaults or {}))
    return cls


def reward_defaults(name: str) -> dict[str, Any]:
    """The default constructor arguments of reward model ``name``."""
    return dict(REWARD_MODELS.info(name).get("defaults") or {})


def reward_choices() -> list[str]:
    """Every value of ``reward.model``: the registered models and ``"gt"``."""
    return [*REWARD_MODELS, GROUND_TRUTH]


__all__ = [
    "GROUND_TRUTH",
    "REWARD_MODELS",
    "PTReward",
    "RewardEnsemble",
    "pearson",
    "register_reward_model",
    "relabel",
    "reward_choices",
    "reward_defaults",
]
