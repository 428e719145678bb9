"""MuJoCo state access: read and restore the physics state of a DMControl or gymnasium MuJoCo env (what a dataset
records per step so that the labelling page can replay it, ``sb3_pref.label.render``)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class PhysicsAccess:
    """Read and restore the MuJoCo state of a DMControl env (through shimmy's ``DmControlCompatibilityV0``) or of a
    gymnasium MuJoCo env (``env.unwrapped.model`` / ``.data``); made by ``physics_access``.

    - ``kind="dm_control"``: the state is dm_control's ``physics.get_state()`` (qpos, qvel, act, plugin state);
    - ``kind="mujoco"``: qpos, qvel, act, then mocap_pos and mocap_quat (flat) where the model has mocap bodies.

    ``set_state`` also runs ``mj_forward``, so positions (bodies, cameras) are those of the state.
    """

    def __init__(self, env: gym.Env, kind: str) -> None:
        self.env, self.kind = env, kind

    @property
    def physics(self) -> Any:
        return self.env.unwrapped._env.physics  # looked up each time: a dm_control task may rebuild its physics

    @property
    def model(self) -> Any:
        return self.physics.model.ptr if self.kind == "dm_control" else self.env.unwrapped.model

    @property
    def data(self) -> Any:
        return self.physics.data.ptr if self.kind == "dm_control" else self.env.unwrapped.data

    def layout(self) -> list[tuple[str, int]]:
        """``(part, width)`` of each part of the state vector, in order."""
        m = self.model
        parts = [("qpos", m.nq), ("qvel", m.nv), ("act", m.na)]
        if self.kind == "dm_control":
            if m.nplugin > 0:
                parts.append(("plugin_state", int(self.data.plugin_state.size)))
        elif m.nmocap > 0:
            parts += [("mocap_pos", 3 * m.nmocap), ("mocap_quat", 4 * m.nmocap)]
        return [(k, int(n)) for k, n in parts]

    def describe(self) -> dict[str, Any]:
        """What the dataset's ``metadata["physics_state"]`` records."""
        parts = self.layout()
        return {"kind": self.kind, "layout": [[k, n] for k, n in parts], "dim": sum(n for _, n in parts)}

    def get_state(self) -> np.ndarray:
        if self.kind == "dm_control":
            return np.array(self.physics.get_state(), dtype=np.float64)
        d = self.data
        parts = [d.qpos, d.qvel, d.act]
        if self.model.nmocap > 0:
            parts += [d.mocap_pos.reshape(-1), d.mocap_quat.reshape(-1)]
        return np.concatenate(parts).astype(np.float64)

    def set_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if self.kind == "dm_control":
            physics = self.physics
            physics.set_state(state)
            physics.forward()
            return
        import mujoco

        parts = self.layout()
        if sum(n for _, n in parts) != state.size:
            raise ValueError(f"physics state has {state.size} values, this env's has {sum(n for _, n in parts)}")
        d, k = self.data, 0
        for name, width in parts:
            target = getattr(d, name)
            target[...] = state[k : k + width].reshape(target.shape)
            k += width
        mujoco.mj_forward(self.model, d)


def physics_access(env: gym.Env, suite: str | None = None) -> PhysicsAccess | None:
    """A ``PhysicsAccess`` for a DMControl or gymnasium MuJoCo env, else ``None`` (MetaWorld, whose replay rebuilds
    scenes from observations, and envs that do not run on MuJoCo)."""
    if suite == "metaworld":
        return None
    u = env.unwrapped
    physics = getattr(getattr(u, "_env", None), "physics", None)
    if physics is not None and hasattr(physics, "get_state") and hasattr(physics, "set_state"):
        return PhysicsAccess(env, "dm_control")
    model, data = getattr(u, "model", None), getattr(u, "data", None)
    is_mujoco = all(type(x).__module__.split(".")[0] == "mujoco" for x in (model, data))
    if is_mujoco and type(model).__name__ == "MjModel" and type(data).__name__ == "MjData":
        return PhysicsAccess(env, "mujoco")
    return None
