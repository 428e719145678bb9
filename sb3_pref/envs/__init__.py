"""Environments: ``make_env`` for MetaWorld, DMControl and gymnasium ids, with success info and real seeding.

Importing this package registers ``sb3_pref/<name>-v0`` gymnasium ids for ``point-reach`` and the paper's tasks
(``gym.make("sb3_pref/box-close-v0")``; ``register_envs(all_tasks=True)`` registers every installed MetaWorld and
DMControl task). Registering imports no simulator; ``import sb3_pref`` imports this package, so it registers too.
"""

from sb3_pref.data.dataset_readers import minari as _minari
from sb3_pref.envs.make import (
    ENV_NAMESPACE,
    PAPER_DMC_TASKS,
    PAPER_METAWORLD_TASKS,
    canonical_name,
    env_id,
    env_suite,
    known_names,
    make_env,
    register_envs,
)

register_envs()
_minari.MAKE_ENV = make_env  # to_minari records the env a dataset came from (the data layer cannot import envs)

__all__ = [
    "ENV_NAMESPACE",
    "PAPER_DMC_TASKS",
    "PAPER_METAWORLD_TASKS",
    "canonical_name",
    "env_id",
    "env_suite",
    "known_names",
    "make_env",
    "register_envs",
]
