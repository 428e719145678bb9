"""Pieces every offline algorithm shares: dataset intake, batch sampling, observation standardisation and an
SB3 ``BaseAlgorithm`` whose ``learn()`` runs gradient steps on a fixed dataset instead of stepping the env.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections import deque
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.precision import DEFAULT_PRECISION, autocast, check_precision, resolve_precision
from sb3_pref.utils import DataError, check_array, obs_stats

OfflineData = OfflineDataset | Mapping | ReplayBuffer
SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")

TRANSITION_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")


# ---------------------------------------------------------------------- dataset intake
def _from_mapping(data: Mapping) -> dict[str, np.ndarray]:
    for key in ("observations", "actions", "rewards", "terminals"):
        if key not in data:
            raise DataError(f"missing key {key!r} in the dataset dict; found {sorted(data)}", field=key)
    obs = check_array(data["observations"], "observations", ndim=2)
    n = len(obs)
    out = {
        "observations": obs,
        "actions": check_array(data["actions"], "actions", ndim=2, length=n),
        "rewards": check_array(data["rewards"], "rewards", ndim=1, length=n),
        "terminals": check_array(data["terminals"], "terminals", ndim=1, length=n),
    }
    if "next_observations" in data:
        out["next_observations"] = check_array(data["next_observations"], "next_observations", ndim=2, length=n)
        return out
    # D4RL env.get_dataset() without next observations: qlearning_dataset's rule, s' = s[i + 1], dropping the
    # last row and rows that end an episode by time limit (their successor starts another episode)
    timeouts = check_array(data.get("timeouts", np.zeros(n)), "timeouts", ndim=1, length=n).astype(bool)
    keep = ~timeouts[:-1]
    out = {k: v[:-1][keep] for k, v in out.items()}
    out["next_observations"] = obs[1:][keep]
    return out


def _from_replay_buffer(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    n = buffer.buffer_size if buffer.full else buffer.pos
    if n == 0:
        raise DataError("the replay buffer is empty", field="observations")
    rows = np.arange(n)
    if buffer.optimize_memory_usage:
        # s' of row i is stored as the obs of row i + 1; the newest row has no successor yet
        rows = rows[rows != (buffer.pos - 1) % buffer.buffer_size]
        next_obs = buffer.observations[(rows + 1) % buffer.buffer_size]
    else:
        next_obs = buffer.next_observations[rows]

    def flat(x: np.ndarray) -> np.ndarray:
        return x.reshape(len(rows) * buffer.n_envs, -1)

    dones, timeouts = buffer.dones[rows], buffer.timeouts[rows]
    return {
        "observations": flat(buffer.observations[rows]),
        "actions": flat(buffer.actions[rows]),
        "rewards": buffer.rewards[rows].reshape(-1),
        "next_observations": flat(next_obs),
        "terminals": (dones * (1 - timeouts)).reshape(-1),
    }


def as_transitions(data: OfflineData) -> dict[str, np.ndarray]:
    """(s, a, r, s', terminal) arrays from an ``OfflineDataset`` (its ground-truth rewards), a D4RL-style dict
    (``env.get_dataset()``, with or without ``next_observations``) or an SB3 ``ReplayBuffer``.

    ``terminals`` marks true ends only: no bootstrapping past them; time-limit ends are bootstrapped.
    """
    if isinstance(data, OfflineDataset):
        out: dict[str, np.ndarray] = data.transitions()
    elif isinstance(data, ReplayBuffer):
        out = _from_replay_buffer(data)
    elif isinstance(data, Mapping):
        out = _from_mapping(data)
    else:
        raise TypeError(
            f"offline data must be an OfflineDataset, a D4RL-style dict or an SB3 ReplayBuffer, got {type(data).__name__}"
        )
    out = {k: np.asarray(out[k], dtype=np.float32) for k in TRANSITION_KEYS}
    n = len(out["observations"])
    if n == 0:
        raise DataError("the dataset has no transitions", field="observations")
    for key in TRANSITION_KEYS:
        check_array(out[key], key, ndim=1 if key in ("rewards", "terminals") else 2, length=n)
    if out["next_observations"].shape[1] != out["observations"].shape[1]:
        raise DataError(
            f"width {out['next_observations'].shape[1]} does not match observations width {out['observations'].shape[1]}",
            field="next_observations",
        )
    if not np.all(np.isin(out["terminals"], (0.0, 1.0))):
        raise DataError("must hold only 0/1 or booleans", field="terminals")
    return out


def check_spaces(transitions: dict[str, np.ndarray], observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise ``DataError`` when the data's obs or action width does not match the spaces."""
    obs_dim, act_dim = transitions["observations"].shape[1], transitions["actions"].shape[1]
    if observation_space.shape != (obs_dim,):
        raise DataError(
            f"dataset observations have width {obs_dim} but the env's observation space has shape {observation_space.shape}",
            field="observations",
        )
    if action_space.shape != (act_dim,):
        raise DataError(
            f"dataset actions have width {act_dim} but the env's action space has shape {action_space.shape}",
            field="actions",
        )


def spaces_from_data(transitions: dict[str, np.ndarray]) -> tuple[spaces.Box, spaces.Box]:
    """Spaces for training without an env: unbounded observations, actions in [-1, 1]."""
    actions = transitions["actions"]
    if np.abs(actions).max() > 1.0 + 1e-6:
        raise DataError(
            f"actions reach {np.abs(actions).max():.3g}, outside [-1, 1]; pass an env so the action bounds are known",
            field="actions",
        )
    obs_dim, act_dim = transitions["observations"].shape[1], actions.shape[1]
    return (
        spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32),
        spaces.Box(-1.0, 1.0, shape=(act_dim,), dtype=np.float32),
    )



# Seconds between two progress lines when stderr is not a terminal (as sb3_pref.data.collect and the reward models).
PROGRESS_INTERVAL_S = 15.0


class StepProgressBar(BaseCallback):
    """Gradient steps done out of the run's total: a tqdm bar on stderr, redrawn in place on a terminal (and erased
    at the end), else a line every ``PROGRESS_INTERVAL_S`` seconds, as the reward models' and the collection's bars.
    ``learn(progress_bar=True)`` adds it."""

    def __init__(self) -> None:
        super().__init__()
        self.bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.bar = tqdm(total=total, desc=type(self.model).__name__.lower(), unit="step", leave=not tty,
                        mininterval=0.5 if tty else PROGRESS_INTERVAL_S, dynamic_ncols=tty)  # fmt: skip

    def _on_step(self) -> bool:
        self.bar.update(1)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


class TransitionSampler:
    """Uniform minibatches of transitions from one device tensor, with no per-step allocation.

    Rows are ``[obs | action | next_obs | reward | 1 - terminal]``; a batch is one ``randint`` and one
    ``index_select`` into a preallocated buffer, returned as column views. The views are overwritten by the
    next ``sample()``.
    """

    def __init__(
        self,
        transitions: dict[str, np.ndarray],
        batch_size: int,
        device: th.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        obs = transitions["observations"]
        self.obs_dim, self.act_dim = obs.shape[1], transitions["actions"].shape[1]
        cols = [
            obs,
            transitions["actions"],
            transitions["next_observations"],
            transitions["rewards"][:, None],
            1.0 - transitions["terminals"][:, None],
        ]
        self.table = th.as_tensor(np.concatenate(cols, 1), dtype=th.float32, device=device).contiguous()
        self.n = len(obs)
        self.batch_size = int(batch_size)
        self.generator = th.Generator(device=device)
        self.generator.manual_seed(int(seed))
        self._idx = th.empty(self.batch_size, dtype=th.long, device=device)
        self._batch = th.empty(self.batch_size, self.table.shape[1], dtype=th.float32, device=device)

    def __len__(self) -> int:
        return self.n

    def sample(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """``(obs, actions, obs_actions, next_obs, rewards, not_done)`` views of one batch."""
        th.randint(self.n, (self.batch_size,), generator=self.generator, out=self._idx)
        th.index_select(self.table, 0, self._idx, out=self._batch)
        b, d, a = self._batch, self.obs_dim, self.act_dim
        return b[:, :d], b[:, d : d + a], b[:, : d + a], b[:, d + a : 2 * d + a], b[:, -2], b[:, -1]


# ---------------------------------------------------------------------- the algorithm base
class OfflineAlgorithm(BaseAlgorithm):
    """An SB3 algorithm that learns from a fixed dataset: ``learn()`` counts gradient steps, never steps the env.

    Data comes from ``dataset=`` (``OfflineDataset``, D4RL-style dict or ``ReplayBuffer``) or, when that is
    ``None``, from ``env.get_dataset()`` (found through wrappers, e.g. ``LearnedRewardWrapper``). The env is
    optional for training when ``dataset`` is given; it is what ``EvalCallback``-style evaluation runs in.

    :param n_steps: gradient steps run by ``learn()`` when ``total_timesteps`` is not given
    :param normalize_obs: standardise observations with the dataset's mean and std (fitted on the first
        ``learn()``, stored in the policy and saved with the model)
    :param precision: ``"fp32"``, ``"bf16"`` (the networks' hidden-layer matmuls in bf16 during training; weights,
        optimizer state, output layers and losses in fp32) or ``"auto"`` (bf16 where the device has fast bf16
        matmuls, see ``sb3_pref.precision``); ``predict`` always runs in fp32
    """

    policy_aliases: dict[str, type] = {}

    def __init__(
        self,
        policy: str | type,
        env: GymEnv | str | None,
        learning_rate: float | Schedule,
        *,
        dataset: OfflineData | None = None,
        n_steps: int = 300_000,
        batch_size: int = 256,
        normalize_obs: bool = True,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        device: th.device | str = "auto",
        seed: int | None = None,
        precision: str = DEFAULT_PRECISION,
    ) -> None:
        check_precision(precision, "precision")
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )
        self.n_steps = int(n_steps)
        self.batch_size = int(batch_size)
        self.normalize_obs = bool(normalize_obs)
        self.precision = precision
        self.dataset = dataset
        self._sampler: TransitionSampler | None = None
        self._obs_stats_fitted = False
        if env is None and dataset is not None:
            self.observation_space, self.action_space = spaces_from_data(as_transitions(dataset))
            self.n_envs = 1

    def _excluded_save_params(self) -> list[str]:
        # user data is not ours to copy into every checkpoint
        return [*super()._excluded_save_params(), "dataset", "_sampler"]

    # ------------------------------------------------------------------ resuming: the random streams
    #: RNG states written by ``save`` and put back by ``load`` / the first sampler built after it, so that
    #: save -> load -> learn draws the batches (and DPPO's dropout masks) that training without the save would have
    #: drawn, instead of replaying the first ones (SB3's load reseeds the global RNG from ``seed``)
    _resume_rng: dict[str, Any] | None = None

    def _samplers(self) -> dict[str, Any]:
        """The batch samplers whose generators a resumed run continues (subclasses add theirs)."""
        return {"sampler": self._sampler}

    def _rng_state(self) -> dict[str, Any]:
        state = dict(self._resume_rng or {})  # states not yet taken by a sampler since load() carry over
        state["torch"] = th.random.get_rng_state()
        if self.device.type == "cuda":
            state["torch_cuda"] = th.cuda.get_rng_state(self.device)
        for name, sampler in self._samplers().items():
            if sampler is not None:
                state[name] = (sampler.generator.device.type, sampler.generator.get_state())
        return state

    def _take_sampler_state(self, name: str) -> th.Tensor | None:
        """The saved generator state of sampler ``name`` (used once), if it was saved on this kind of device."""
        if not self._resume_rng or self._resume_rng.get(name) is None:
            return None
        device_type, state = self._resume_rng.pop(name)
        return state if device_type == th.device(self.device).type else None

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        pending = self._resume_rng
        self._resume_rng = self._rng_state()
        try:
            super().save(path, exclude, include)
        finally:
            self._resume_rng = pending

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> Any:
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        state = model._resume_rng
        if state and model.seed is not None:  # where SB3's load reseeded the global RNG from seed
            th.random.set_rng_state(state.pop("torch"))
            cuda_state = state.pop("torch_cuda", None)
            if cuda_state is not None and model.device.type == "cuda":
                th.cuda.set_rng_state(cuda_state, model.device)
        return model

    @property
    def precision_(self) -> str:
        """The precision training runs in on this device: ``"fp32"`` or ``"bf16"``."""
        return resolve_precision(getattr(self, "precision", "fp32"), self.device)

    def _autocast(self) -> Any:
        """The autocast context of the training losses (a no-op in fp32)."""
        return autocast(self.precision_, self.device)

    # ------------------------------------------------------------------ data
    def set_dataset(self, dataset: OfflineData | None) -> None:
        """Train on ``dataset`` from the next ``learn()`` (``None``: use the env's ``get_dataset()``)."""
        self.dataset = dataset
        self._sampler = None

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        if self.dataset is None:
            self._sampler = None  # the new env may carry other data

    def _load_data(self) -> dict[str, np.ndarray]:
        if self.dataset is not None:
            return as_transitions(self.dataset)
        if self.env is None:
            raise ValueError(
                f"{type(self).__name__} has no offline data: pass dataset=... or an env with get_dataset(), "
                "e.g. LearnedRewardWrapper(env, reward_model, dataset=offline_dataset)"
            )
        try:
            data = self.env.env_method("get_dataset", indices=0)[0]
        except AttributeError as exc:
            raise ValueError(
                f"{type(self).__name__} has no offline data: the env has no get_dataset() ({exc}); pass dataset=... or wrap "
                "the env in LearnedRewardWrapper(env, reward_model, dataset=offline_dataset)"
            ) from exc
        return as_transitions(data)

    def _prepare_data(self) -> TransitionSampler:
        """Build the sampler once per data source: check widths, fit/apply obs stats, scale actions to [-1, 1]."""
        if self._sampler is not None:
            return self._sampler
        tr = self._load_data()
        check_spaces(tr, self.observation_space, self.action_space)
        if self.normalize_obs and not self._obs_stats_fitted:
            self.policy.set_obs_stats(*obs_stats(tr["observations"]))  # type: ignore[attr-defined]
            self._obs_stats_fitted = True
        if self.normalize_obs:
            mean = self.policy.obs_mean.cpu().numpy()  # type: ignore[attr-defined]
            std = self.policy.obs_std.cpu().numpy()  # type: ignore[attr-defined]
            tr["observations"] = (tr["observations"] - mean) / std
            tr["next_observations"] = (tr["next_observations"] - mean) / std
        actions = self.policy.scale_action(tr["actions"])
        outside = np.abs(actions) > 1.0 + 1e-6
        if outside.any():
            warnings.warn(
                f"{outside.any(1).mean():.1%} of the dataset's actions lie outside the action space; clipped to its bounds",
                stacklevel=3,
            )
        tr["actions"] = np.clip(actions, -1.0, 1.0).astype(np.float32)
        saved = self._take_sampler_state("sampler")  # resuming after load(): continue the saved stream
        # else a seed from the global RNG, which set_random_seed(seed) fixed (on resume nothing is drawn from it, so
        # its stream continues as it would have without the save)
        seed = 0 if saved is not None else int(th.randint(0, 2**62, (1,)).item())
        self._sampler = TransitionSampler(tr, self.batch_size, self.device, seed)
        if saved is not None:
            self._sampler.generator.set_state(saved)
        return self._sampler

    # ------------------------------------------------------------------ learning
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's set-up (counters, logger, callbacks) without resetting the env: offline training never steps it."""
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        return total_timesteps, self._init_callback(callback, progress_bar)

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's wrapping (a ``DummyVecEnv``) without a ``Monitor`` and without its messages: offline training never
        steps this env (it gives the spaces; evaluation makes its own envs), so there is nothing to monitor."""
        return BaseAlgorithm._wrap_env(env, 0, monitor_wrapper=False)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, with our tqdm bar (the style of every other long stage) instead of SB3's rich one."""
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, StepProgressBar()])
        callback.init_callback(self)
        return callback

    def learn(
        self: SelfOfflineAlgorithm,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineAlgorithm:
        """Run ``total_timesteps`` gradient steps (default ``n_steps``); callbacks see one ``on_step`` per step,
        so ``eval_freq`` / ``save_freq`` count gradient steps. Logs every ``log_interval`` steps."""
        total_timesteps = self.n_steps if total_timesteps is None else int(total_timesteps)
        self._prepare_data()
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        self.policy.set_training_mode(True)
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            if not callback.on_step():
                break
            if log_interval > 0 and self.num_timesteps % log_interval == 0:
                self._dump_logs()
        callback.on_training_end()
        return self

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; deterministic (the policy's mean action) by default, as offline RL evaluates."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def _dump_logs(self) -> None:
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self._record_train_stats()
        self.logger.dump(step=self.num_timesteps)

    def _record_train_stats(self) -> None:
        """Subclasses record their losses here (called at each log dump)."""

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        raise NotImplementedError
