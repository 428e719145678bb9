"""``PointReach``: a tiny 2-D reaching task for fast tests, and a mixed-quality offline dataset for it.

The point starts anywhere in the arena ``[-1, 1]^2``; the action is a velocity in ``[-1, 1]^2`` (scaled by
``step_size``); the reward is ``-distance`` to the goal, plus ``success_bonus`` on the step that reaches it.
The episode succeeds (``info["is_success"]``) when the point is within ``success_radius`` of the goal and
then terminates (``terminate_on_success=True``) or runs on to the time limit (MetaWorld-like).
Observation: ``[x, y, goal_x, goal_y]``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from gymnasium.wrappers import TimeLimit

from sb3_pref.data.dataset import OfflineDataset

ENV_ID = "sb3_pref/PointReach-v0"
MAX_EPISODE_STEPS = 50


class PointReach(gym.Env, EzPickle):
    """2-D point reaching a goal (fixed, or drawn at each reset when ``goal=None``).

    ``render_mode="rgb_array"``: ``render()`` draws the arena (``render_size`` pixels square, uint8 RGB), the goal
    with its success radius (green) and the point (red; blue once it is inside the success radius).
    Pickles by its constructor arguments (``EzPickle``), as gymnasium's own envs.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        goal: tuple[float, float] | None = (0.5, 0.5),
        step_size: float = 0.1,
        success_radius: float = 0.1,
        success_bonus: float = 1.0,
        terminate_on_success: bool = True,
        render_mode: str | None = None,
        render_size: int = 240,
    ) -> None:
        EzPickle.__init__(self, goal, step_size, success_radius, success_bonus, terminate_on_success, render_mode, render_size)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if int(render_size) < 16:
            raise ValueError(f"render_size must be >= 16 pixels, got {render_size}")
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64)
        if self.goal is not None and (self.goal.shape != (2,) or np.any(np.abs(self.goal) > 1)):
            raise ValueError(f"goal must be two numbers in [-1, 1], got {goal!r}")
        self.step_size = float(step_size)
        self.success_radius = float(success_radius)
        self.success_bonus = float(success_bonus)
        self.terminate_on_success = bool(terminate_on_success)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._pos = np.zeros(2)
        self._goal = np.zeros(2) if self.goal is None else self.goal.copy()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._pos, self._goal]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._pos, self._goal = _initial_state(self.np_random, 1, self.goal)
        self._pos, self._goal = self._pos[0], self._goal[0]
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        pos, reward, success = _dynamics(self._pos[None], self._goal[None], np.asarray(action)[None], self)
        self._pos = pos[0]
        success_now = bool(success[0])
        terminated = success_now and self.terminate_on_success
        return self._obs(), float(reward[0]), terminated, False, {"is_success": success_now}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("PointReach.render() was called without a render_mode; pass render_mode='rgb_array'")
            return None
        return _draw(self._pos, self._goal, self.success_radius, self.render_size)


def _draw(pos: np.ndarray, goal: np.ndarray, success_radius: float, size: int) -> np.ndarray:
    """An RGB frame of the arena [-1, 1]^2 (y up): border, goal disc of ``success_radius``, the point."""
    frame = np.full((size, size, 3), 245, dtype=np.uint8)
    frame[[0, -1], :] = frame[:, [0, -1]] = 120
    scale = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]

    def disc(center: np.ndarray, radius_px: float) -> np.ndarray:
        cx, cy = (center[0] + 1.0) * scale, (1.0 - center[1]) * scale
        return (xx - cx) ** 2 + (yy - cy) ** 2 <= radius_px**2

    frame[disc(goal, max(success_radius * scale, 2.0))] = (120, 200, 120)
    frame[disc(goal, 2.0)] = (30, 120, 30)
    inside = np.linalg.norm(np.asarray(pos) - np.asarray(goal)) <= success_radius
    frame[disc(pos, max(size / 40.0, 2.0))] = (40, 80, 220) if inside else (220, 50, 50)
    return frame


def _initial_state(rng: np.random.Generator, n: int, goal: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    pos = rng.uniform(-1.0, 1.0, size=(n, 2)).astype(np.float32).astype(np.float64)
    goals = rng.uniform(-1.0, 1.0, size=(n, 2)) if goal is None else np.broadcast_to(goal, (n, 2)).copy()
    return pos, goals


def _dynamics(
    pos: np.ndarray, goal: np.ndarray, action: np.ndarray, env: PointReach
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched step: (positions (n, 2), rewards (n,), success (n,)); shared by the env and the data generator."""
    action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    # float32 round trip so the dataset's observations are exactly what the env returns
    new_pos = np.clip(pos + env.step_size * action, -1.0, 1.0).astype(np.float32).astype(np.float64)
    dist = np.linalg.norm(new_pos - goal, axis=-1)
    success = dist <= env.success_radius
    reward = -dist + env.success_bonus * success
    return new_pos, reward, success


class PointReachExpert:
    """The scripted expert of ``PointReach`` (as MetaWorld's policies: ``get_action(obs)``): full speed straight at
    the goal, slowing to land on it. ``collect_dataset("point-reach", source="scripted")`` degrades it."""

    def __init__(self, step_size: float = 0.1) -> None:
        self.step_size = float(step_size)

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        return np.clip((obs[2:4] - obs[0:2]) / self.step_size, -1.0, 1.0)


def make_point_env(max_episode_steps: int = MAX_EPISODE_STEPS, **kwargs: Any) -> gym.Env:
    """``PointReach(**kwargs)`` under a ``TimeLimit`` of ``max_episode_steps``."""
    return TimeLimit(PointReach(**kwargs), max_episode_steps=max_episode_steps)


def make_point_dataset(
    n_episodes: int = 200,
    seed: int = 0,
    noise: float = 0.3,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    **env_kwargs: Any,
) -> OfflineDataset:
    """Mixed-quality offline data for ``PointReach``: episode ``i`` takes a uniform random action with
    probability ``p_i`` (``p_i`` spread evenly over [0, 1] across episodes, shuffled) and otherwise the
    expert's action (straight at the goal) plus Gaussian noise of std ``noise``.

    Episodes are simulated in lockstep; an episode ends on success (``terminals``, if the env terminates on
    success) or at ``max_episode_steps`` (``timeouts``).
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    env = PointReach(**env_kwargs)
    rng = np.random.default_rng(seed)
    pos, goal = _initial_state(rng, n_episodes, env.goal)
    p_random = rng.permutation(np.linspace(0.0, 1.0, n_episodes))
    alive = np.ones(n_episodes, dtype=bool)
    steps: list[dict[str, np.ndarray]] = []
    for t in range(max_episode_steps):
        to_goal = (goal - pos) / env.step_size
        expert = np.clip(to_goal, -1.0, 1.0) + noise * rng.standard_normal((n_episodes, 2))
        random = rng.uniform(-1.0, 1.0, size=(n_episodes, 2))
        action = np.where((rng.random(n_episodes) < p_random)[:, None], random, expert)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        new_pos, reward, success = _dynamics(pos, goal, action, env)
        terminal = success & env.terminate_on_success
        steps.append(
            {
                "alive": alive.copy(),
                "observations": np.concatenate([pos, goal], 1),
                "actions": action,
                "rewards": reward,
                "next_observations": np.concatenate([new_pos, goal], 1),
                "terminals": terminal,
                "timeouts": ~terminal & (t == max_episode_steps - 1),
                "successes": success,
            }
        )
        alive &= ~terminal
        pos = new_pos
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")
    stacked = {k: np.stack([s[k] for s in steps], 1) for k in (*keys, "alive")}  # (n_episodes, T, ...)
    episodes = [{k: stacked[k][i][stacked["alive"][i]] for k in keys} for i in range(n_episodes)]
    meta = {
        "name": "point-reach-mixed",
        "env": ENV_ID,
        "source": "sb3_pref.envs.point.make_point_dataset",
        "seed": seed,
        "noise": noise,
        "max_episode_steps": max_episode_steps,
        **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in env_kwargs.items()},
    }
    return OfflineDataset.from_episodes(episodes, metadata=meta)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sb3_pref.envs.point:PointReach", max_episode_steps=MAX_EPISODE_STEPS)
