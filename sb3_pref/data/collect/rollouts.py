"""Rollouts: episodes of a policy in an env (``rollout``), the recorder of SAC's online episodes, and the recorder of
the MuJoCo physics state at every step (``sb3_pref.envs.physics``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.envs.make import env_suite, make_env
from sb3_pref.envs.physics import PhysicsAccess, physics_access


Policy = Callable[[np.ndarray], np.ndarray]

# ---------------------------------------------------------------------------------------------- rollouts
# Seconds between two progress lines when stderr is not a terminal (a log file, a pipe, CI): one line each
# PROGRESS_INTERVAL_S instead of a bar redrawn in place (as sb3_pref.reward._common.epoch_bar does).
PROGRESS_INTERVAL_S = 15.0

def _progress_bar(total: int | None, desc: str, enabled: bool, unit: str = "ep") -> Any:
    """A tqdm bar on stderr, shown when ``enabled``: redrawn in place on a terminal (and erased at the end), else a
    line every ``PROGRESS_INTERVAL_S`` seconds plus a last one at the end, so that logs stay readable."""
    import sys

    from tqdm.auto import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=total or None, desc=desc, unit=unit, disable=not enabled, leave=not tty,
                mininterval=0.5 if tty else PROGRESS_INTERVAL_S, dynamic_ncols=tty)  # fmt: skip


def _resume_bar(bar: Any, n: int) -> None:
    """Start ``bar`` at ``n`` steps already done (a resumed collection), kept out of its rate and time left."""
    bar.initial = bar.n = bar.last_print_n = int(n)
    bar.refresh()


def rollout(
    env: gym.Env,
    policy: Policy,
    n_episodes: int | None = None,
    n_steps: int | None = None,
    begin_episode: Callable[[int], None] | None = None,
    progress: bool = False,
    desc: str = "collect",
    on_episode: Callable[[], None] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Roll out ``policy`` for ``n_episodes`` whole episodes (or until ``n_steps`` transitions, in whole episodes).

    ``env`` must already be seeded (``make_env(name, seed=...)``); ``begin_episode(i)`` is called before episode ``i``,
    ``on_episode()`` after each one (a ``StageEstimate``'s tick, a worker's progress message).
    """
    if (n_episodes is None) == (n_steps is None):
        raise ValueError("give exactly one of n_episodes and n_steps")
    episodes: list[dict[str, np.ndarray]] = []
    total = n_success = 0
    bar = _progress_bar(n_episodes, desc, progress)
    try:
        while (n_episodes is not None and len(episodes) < n_episodes) or (n_steps is not None and total < n_steps):
            if begin_episode is not None:
                begin_episode(len(episodes))
            obs, _ = env.reset()
            cols: dict[str, list[Any]] = {
                k: []
                for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")
            }
            done = False
            while not done:
                action = policy(obs)
                next_obs, reward, terminated, truncated, info = env.step(action)
                cols["observations"].append(obs)
                cols["actions"].append(action)
                cols["rewards"].append(reward)
                cols["next_observations"].append(next_obs)
                cols["terminals"].append(terminated)
                cols["timeouts"].append(truncated and not terminated)
                cols["successes"].append(bool(info.get("success", info.get("is_success", False))))
                obs = next_obs
                done = terminated or truncated
            ep = {k: np.asarray(v) for k, v in cols.items()}
            ep["actions"] = ep["actions"].reshape(len(ep["rewards"]), -1)
            episodes.append(ep)
            total += len(ep["rewards"])
            n_success += bool(ep["successes"].any())
            # the postfix is drawn by the update (a refresh of its own would ignore the bar's interval)
            bar.set_postfix(steps=total, success=f"{n_success / len(episodes):.2f}", refresh=False)
            bar.update(1)
            if on_episode is not None:
                on_episode()
    finally:
        bar.close()
    return episodes

class _Recorder(gym.Wrapper):
    """Record every transition the agent makes (what SAC's replay buffer holds, plus per-step success)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[dict[str, list[Any]]] = []
        self._obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._obs, info = self.env.reset(**kwargs)
        self.episodes.append(
            {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")}
        )
        return self._obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        ep = self.episodes[-1]
        ep["observations"].append(np.asarray(self._obs, dtype=np.float32).reshape(-1))
        ep["actions"].append(np.asarray(action, dtype=np.float32).reshape(-1))
        ep["rewards"].append(float(reward))
        ep["next_observations"].append(np.asarray(next_obs, dtype=np.float32).reshape(-1))
        ep["terminals"].append(bool(terminated))
        ep["timeouts"].append(bool(truncated and not terminated))
        ep["successes"].append(bool(info.get("success", info.get("is_success", False))))
        self._obs = next_obs
        return next_obs, reward, terminated, truncated, info

    def finished_episodes(self) -> list[dict[str, np.ndarray]]:
        out = []
        for ep in self.episodes:
            if not ep["rewards"]:
                continue
            arrays = {k: np.asarray(v) for k, v in ep.items()}
            if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
                # The run stopped mid-episode: the cut is a time limit, not a true end (bootstrap past it).
                arrays["timeouts"][-1] = True
            out.append(arrays)
        return out

# ---------------------------------------------------------------------------------------------- physics states
class _PhysicsStateRecorder(gym.Wrapper):
    """Record the physics state at every observation the agent sees (after each reset and each step), with no
    random draws of its own: the other arrays are those collected without it."""

    def __init__(self, env: gym.Env, access: PhysicsAccess):
        super().__init__(env)
        self.access = access
        self.episodes: list[list[np.ndarray]] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        out = self.env.reset(**kwargs)
        self.episodes.append([self.access.get_state()])
        return out

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        out = self.env.step(action)
        self.episodes[-1].append(self.access.get_state())
        return out

    @classmethod
    def wrap(cls, env: gym.Env, suite: str) -> tuple[gym.Env, _PhysicsStateRecorder | None]:
        """``env`` wrapped in a recorder if it runs on MuJoCo (not MetaWorld), with the recorder (else None)."""
        access = physics_access(env, suite)
        if access is None:
            return env, None
        recorder = cls(env, access)
        return recorder, recorder

    @staticmethod
    def attach_to(recorder: _PhysicsStateRecorder | None, episodes: list[dict[str, np.ndarray]]) -> dict[str, Any]:
        """Add ``physics_states`` (the state at each row's observation) to the collected ``episodes``; returns the
        metadata to add, ``{"physics_state": layout}``, or ``{}`` (and adds nothing) without a recorder or if the
        recorded episodes do not line up with the collected ones."""
        if recorder is None:
            return {}
        states = [np.stack(ep[:-1]) for ep in recorder.episodes if len(ep) > 1]  # the state after the last step: unused
        if [len(s) for s in states] != [len(ep["rewards"]) for ep in episodes]:
            import warnings

            warnings.warn("physics states do not line up with the collected episodes; not storing them", stacklevel=2)
            return {}
        for ep, st in zip(episodes, states, strict=True):
            ep["physics_states"] = st
        return {"physics_state": recorder.access.describe()}

def _episode_steps(env: gym.Env) -> int:
    spec_steps = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    try:
        steps = env.get_wrapper_attr("_max_episode_steps")
    except AttributeError:
        steps = spec_steps
    return int(steps or 1000)


def open_env(env_name: str, seed: int, env_kwargs: dict[str, Any]) -> tuple[gym.Env, bool, _PhysicsStateRecorder | None]:
    """The env a dataset is collected in: seeded, Dict observations flattened (in gymnasium's key order; True when
    they were), and the physics-state recorder around a MuJoCo env (else None)."""
    env = make_env(env_name, seed=seed, **env_kwargs)
    flattened = not isinstance(env.observation_space, gym.spaces.Box)
    if flattened:  # e.g. gymnasium-robotics goal envs
        env = gym.wrappers.FlattenObservation(env)
    env, recorder = _PhysicsStateRecorder.wrap(env, env_suite(env_name))
    return env, flattened, recorder
