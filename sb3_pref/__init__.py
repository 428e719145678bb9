"""sb3-pref: offline preference-based RL for Stable-Baselines3.

Public names are imported lazily so that ``import sb3_pref`` stays cheap (torch and the
simulators load only when a name that needs them is first used). Importing registers the
``sb3_pref/<task>-v0`` gymnasium ids (``gym.make("sb3_pref/point-reach-v0")``, ``gym.register_envs(sb3_pref)``);
that imports gymnasium, not a simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_pref._version import __version__

# public name -> module that defines it
_EXPORTS = {
    "make_env": "sb3_pref.envs.make",
    "LearnedRewardWrapper": "sb3_pref.envs.wrappers",
    "VecLearnedRewardWrapper": "sb3_pref.envs.wrappers",
    "OfflineDataset": "sb3_pref.data.dataset",
    "PreferenceDataset": "sb3_pref.data.preferences",
    "ScriptedTeacher": "sb3_pref.data.teacher",
    "collect_dataset": "sb3_pref.data.collect",
    "RewardEnsemble": "sb3_pref.reward.ensemble",
    "PTReward": "sb3_pref.reward.pt",
    "relabel": "sb3_pref.reward.relabel",
    "CUDAAugmenter": "sb3_pref.augment.cuda",
    "make_augmenter": "sb3_pref.augment",
    "IQL": "sb3_pref.algos.iql.iql",
    "IPL": "sb3_pref.algos.ipl.ipl",
    "DPPO": "sb3_pref.algos.dppo.dppo",
    "evaluate": "sb3_pref.evaluation",
    "make_pref_env": "sb3_pref.pipeline",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sb3_pref' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


# Register the gymnasium ids (string entry points: no simulator is imported until an env is made).
importlib.import_module("sb3_pref.envs")
