"""Reward relabeling wrappers: the env (and its offline dataset) seen through a learned reward r-hat(s, a).

``LearnedRewardWrapper`` is the gymnasium wrapper offline algorithms train through (``get_dataset()``) and
evaluate in; ``VecLearnedRewardWrapper`` is the SB3 ``VecEnv`` version for online training with batched
reward inference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import RecordConstructorArgs
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.reward.relabel import relabel
from sb3_pref.utils import DataError

NORMALIZE_MODES = (None, "minmax")


def _check_box(space: spaces.Space, what: str) -> int:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise TypeError(f"LearnedRewardWrapper needs a flat Box {what} space, got {space}")
    return int(space.shape[0])


def _check_reward_model(reward_model: Any) -> None:
    if reward_model is not None and not callable(getattr(reward_model, "predict", None)):
        raise TypeError(
            "reward_model must have predict(obs (N, obs_dim), actions (N, act_dim)) -> (N,); "
            f"got {type(reward_model).__name__}"
        )


def predict_rewards(reward_model: Any, obs: np.ndarray, actions: np.ndarray, batch_size: int = 65_536) -> np.ndarray:
    """``reward_model.predict`` over rows in batches, checking that each call returns shape (N,)."""
    obs = np.asarray(obs, dtype=np.float32)
    actions = np.asarray(actions, dtype=np.float32)
    out = np.empty(len(obs), dtype=np.float32)
    for lo in range(0, len(obs), batch_size):
        o, a = obs[lo : lo + batch_size], actions[lo : lo + batch_size]
        r = np.asarray(reward_model.predict(o, a))
        if r.shape != (len(o),):
            raise ValueError(
                f"reward_model.predict returned shape {r.shape} for {len(o)} rows; expected ({len(o)},) (one reward per row)"
            )
        out[lo : lo + batch_size] = r
    if not np.all(np.isfinite(out)):
        raise ValueError("reward_model.predict returned NaN or inf")
    return out


def _relabel(dataset: OfflineDataset, reward_model: Any) -> np.ndarray:
    """Raw per-step r-hat over the dataset (``sb3_pref.reward.relabel``)."""
    rewards = np.asarray(relabel(dataset, reward_model), dtype=np.float32)
    if rewards.shape != (len(dataset),):
        raise ValueError(f"relabel returned shape {rewards.shape}; expected ({len(dataset)},)")
    return rewards


class LearnedRewardWrapper(gym.Wrapper, RecordConstructorArgs):
    """Replace the env's reward by ``reward_model.predict(obs_before_step, action)``; keep the original in
    ``info["gt_reward"]``.

    :param env: a gymnasium env with flat Box observation and action spaces
    :param reward_model: anything with ``predict(obs (N, d), actions (N, a)) -> (N,)``; ``None`` keeps the
        ground-truth reward (the oracle baseline) and ``get_dataset()`` then returns GT rewards
    :param dataset: the offline data (``OfflineDataset``) that ``get_dataset()`` returns relabeled
    :param normalize: ``None`` (raw r-hat) or ``"minmax"``: scale r-hat to [0, 1] by its min and max over the
        dataset; the same affine map is applied to the rewards ``step()`` returns

    The constructor arguments are recorded (``RecordConstructorArgs``, by reference: the model and the dataset are
    not copied), so ``env.spec`` of a wrapper around a ``make_env`` env rebuilds it (``gym.make(env.spec)``: the same
    reward model and dataset, the ``"minmax"`` scale fitted again from the dataset).
    """

    def __init__(
        self, env: gym.Env, reward_model: Any, dataset: OfflineDataset | None = None, normalize: str | None = None
    ) -> None:
        RecordConstructorArgs.__init__(
            self, _disable_deepcopy=True, reward_model=reward_model, dataset=dataset, normalize=normalize
        )
        gym.Wrapper.__init__(self, env)
        obs_dim = _check_box(env.observation_space, "observation")
        act_dim = _check_box(env.action_space, "action")
        _check_reward_model(reward_model)
        if normalize not in NORMALIZE_MODES:
            raise ValueError(f"normalize must be one of {NORMALIZE_MODES}, got {normalize!r}")
        if normalize is not None and (dataset is None or reward_model is None):
            raise ValueError(f"normalize={normalize!r} needs a dataset and a reward_model (the scale comes from the dataset)")
        if dataset is not None:
            if not isinstance(dataset, OfflineDataset):
                raise TypeError(f"dataset must be an OfflineDataset, got {type(dataset).__name__}")
            if dataset.obs_dim != obs_dim:
                raise DataError(
                    f"dataset obs_dim {dataset.obs_dim} does not match the env's observation space shape "
                    f"{env.observation_space.shape}",
                    field="observations",
                )
            if dataset.act_dim != act_dim:
                raise DataError(
                    f"dataset act_dim {dataset.act_dim} does not match the env's action space shape {env.action_space.shape}",
                    field="actions",
                )
        self.reward_model = reward_model
        self.dataset = dataset
        self.normalize = normalize
        self._last_obs: np.ndarray | None = None
        self._dataset_cache: dict[str, np.ndarray] | None = None
        self._scale: tuple[float, float] | None = None  # (offset, 1 / range) for minmax

    # ------------------------------------------------------------------ offline data
    def _fit_scale(self) -> np.ndarray:
        assert self.dataset is not None
        raw = _relabel(self.dataset, self.reward_model)
        if self.normalize == "minmax":
            lo, hi = float(raw.min()), float(raw.max())
            self._scale = (lo, 1.0 / (hi - lo) if hi > lo else 1.0)
            raw = self._apply_scale(raw)
        return raw

    def _apply_scale(self, r: np.ndarray) -> np.ndarray:
        if self._scale is None:
            return r
        lo, inv = self._scale
        return ((r - lo) * inv).astype(np.float32)

    def get_dataset(self) -> dict[str, np.ndarray]:
        """The offline dataset as a D4RL-style dict, rewards relabeled by r-hat (GT when reward_model is None).

        Computed once, then cached.
        """
        if self.dataset is None:
            raise AttributeError("this LearnedRewardWrapper carries no offline dataset; pass dataset= at construction")
        if self._dataset_cache is None:
            rewards = None if self.reward_model is None else self._fit_scale()
            self._dataset_cache = self.dataset.get_dataset(rewards=rewards)
        return self._dataset_cache

    # ------------------------------------------------------------------ online interaction
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = np.asarray(obs, dtype=np.float32).copy()
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["gt_reward"] = float(reward)
        if self.reward_model is not None:
            if self.normalize is not None and self._scale is None:
                self._fit_scale()
            act = np.asarray(action, dtype=np.float32).reshape(1, -1)
            reward = float(self._apply_scale(predict_rewards(self.reward_model, self._last_obs[None], act))[0])
        self._last_obs = np.asarray(obs, dtype=np.float32).copy()
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ copies
    def copy_recipe(self, inner: Callable[[], gym.Env]) -> RewardEnvRecipe:
        """A recipe (picklable if ``inner`` and the reward model are) for copies of this wrapper around ``inner()``.

        The copies share the reward model and the normalisation constants and carry no dataset, so they never
        relabel it; an unfitted ``"minmax"`` scale is fitted here first, as this wrapper's first ``step()`` would.
        ``sb3_pref.evaluate`` uses it to step several episodes side by side.
        """
        if self.reward_model is not None and self.normalize is not None and self._scale is None:
            self._fit_scale()
        return RewardEnvRecipe(inner, self.reward_model, self.normalize, self._scale)


@dataclasses.dataclass(frozen=True)
class RewardEnvRecipe:
    """Makes ``LearnedRewardWrapper(inner(), reward_model)`` with fixed normalisation constants (see ``copy_recipe``)."""

    inner: Callable[[], gym.Env]
    reward_model: Any
    normalize: str | None
    scale: tuple[float, float] | None

    def __call__(self) -> LearnedRewardWrapper:
        env = LearnedRewardWrapper(self.inner(), self.reward_model)
        env.normalize, env._scale = self.normalize, self.scale
        return env


class VecLearnedRewardWrapper(VecEnvWrapper, RecordConstructorArgs):
    """SB3 ``VecEnv`` wrapper: rewards ``reward_model.predict(obs_before_step, actions)`` for all envs in one
    batched call; the original rewards go to ``info["gt_reward"]``.

    The obs before each step is kept from the previous ``reset``/``step``. When a sub-env auto-resets, the obs
    a ``VecEnv`` returns is already the new episode's first obs; the reward of that last step still uses the
    stored obs from before it, so r-hat(s, a) is the reward of the transition that actually happened.
    Scaling (``"minmax"``) is not applied here; wrap the reward model instead.
    """

    def __init__(self, venv: VecEnv, reward_model: Any) -> None:
        VecEnvWrapper.__init__(self, venv)  # first: VecEnvWrapper's attribute lookup needs self.venv
        RecordConstructorArgs.__init__(self, _disable_deepcopy=True, reward_model=reward_model)
        _check_box(venv.observation_space, "observation")
        _check_box(venv.action_space, "action")
        if reward_model is None:
            raise TypeError("VecLearnedRewardWrapper needs a reward_model (use the plain VecEnv for ground-truth rewards)")
        _check_reward_model(reward_model)
        self.reward_model = reward_model
        self._last_obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._last_obs = np.asarray(obs, dtype=np.float32).copy()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        self.venv.step_async(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        if self._last_obs is None or self._actions is None:
            raise RuntimeError("call reset() before step()")
        obs, gt_rewards, dones, infos = self.venv.step_wait()
        rewards = predict_rewards(self.reward_model, self._last_obs, self._actions)
        for info, r in zip(infos, gt_rewards, strict=True):
            info["gt_reward"] = float(r)
        self._last_obs = np.asarray(obs, dtype=np.float32).copy()
        return obs, rewards, dones, infos
