"""algos stage: offline algorithms in the SB3 mould (IQL; IPL and DPPO reuse ``algos.common``).

``ALGOS`` names every policy learner the zoo can train. Entries are imported on first use. A class whose
``learns_from_preferences`` is true (IPL, DPPO) takes the preference pairs directly (``preferences=``, ``dataset=``)
and needs no reward model.
"""

from __future__ import annotations

from typing import Any

from sb3_pref.registry import Registry

ALGOS: Registry[type] = Registry("algorithm")
ALGOS.register("iql", "sb3_pref.algos.iql.iql:IQL")
ALGOS.register("ipl", "sb3_pref.algos.ipl.ipl:IPL")
ALGOS.register("dppo", "sb3_pref.algos.dppo.dppo:DPPO")


def register_algo(name: str, cls: type | None = None, *, replace: bool = False) -> Any:
    """Register an offline algorithm class under ``name`` (also a class decorator). It takes
    ``(policy, env, learning_rate=..., n_steps=..., seed=, device=, verbose=, policy_kwargs=)`` like IQL, and
    ``preferences=`` / ``dataset=`` when its ``learns_from_preferences`` is true."""
    if cls is None:
        return lambda c: register_algo(name, c, replace=replace)
    ALGOS.register(name, cls, replace=replace)
    return cls


def learns_from_preferences(name: str) -> bool:
    """Whether algorithm ``name`` learns from the preferences directly (no reward model)."""
    return bool(getattr(ALGOS[name], "learns_from_preferences", False))


__all__ = ["ALGOS", "learns_from_preferences", "register_algo"]
