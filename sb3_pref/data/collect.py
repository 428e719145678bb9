"""``collect_dataset``: make an offline dataset by rolling out scripted experts, SAC or a given policy.

Sources:

- ``scripted`` (default for MetaWorld): MetaWorld's scripted experts mixed with novice behaviour, with a quality
  that rises over the dataset like a learning agent's replay buffer (see ``ScriptedMixture``, docs/datasets.md).
- ``sac`` (default elsewhere): SB3 SAC trained online on the ground-truth reward; the dataset is its replay buffer.
- ``policy``: roll out an SB3 model zip, an already loaded model, or ``"random"``.

Datasets are cached under ``<data_root>/datasets/<env>/<source>-e<episodes>-s<seed>.npz`` with a dataset card
(``.card.json``) next to them.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import env_suite, make_env, canonical_name
from sb3_pref.utils import DataError, atomic_path, data_root

SOURCES = ("scripted", "sac", "policy")

# Default sizes (see docs/datasets.md for why).
DEFAULT_EPISODES = {"scripted": 300, "policy": 100}
DEFAULT_SAC_STEPS = 100_000

Policy = Callable[[np.ndarray], np.ndarray]

# quality_schedule's ``power`` per MetaWorld task, calibrated so that 20-40 % of the episodes succeed
# (measured in docs/datasets.md); tasks not listed use 1.0 (quality rising linearly).
SCRIPTED_POWER = {
    "box-close": 0.6,
    "button-press-topdown": 2.0,
    "button-press-topdown-wall": 2.0,
    "dial-turn": 0.7,
    "sweep": 0.6,
    "sweep-into": 0.7,
    "drawer-open": 1.3,
    "lever-pull": 0.7,
}


# ---------------------------------------------------------------------------------------------- scripted
def quality_schedule(n_episodes: int, rng: np.random.Generator, jitter: float = 0.15, power: float = 1.0) -> np.ndarray:
    """Per-episode quality in [0, 1]: rises linearly over the dataset (``t ** power``) plus Gaussian jitter,
    as the episodes of a learning agent's replay buffer get better over time."""
    t = np.linspace(0.0, 1.0, n_episodes) if n_episodes > 1 else np.ones(1)
    return np.clip(t**power + rng.normal(0.0, jitter, n_episodes), 0.0, 1.0)


class ScriptedMixture:
    """A MetaWorld expert (or ``point-reach``'s, which heads straight for the goal) degraded by a quality ``q`` in
    [0, 1] (``q = 1``: the expert with small noise).

    Three kinds of mistakes, all scaled by ``1 - q``:

    - a hand-position bias, fixed for the episode, in what the expert sees (``bias * (1 - q)`` metres, per axis):
      the expert confidently aims next to the object or goal, as a half-trained policy does;
    - novice chunks: each ``chunk`` steps, with probability ``novice * (1 - q)`` the actions are temporally
      correlated random actions instead of the expert's;
    - Gaussian action noise with standard deviation ``noise_min + (noise_max - noise_min) * (1 - q)``.
    """

    def __init__(
        self,
        task: str,
        rng: np.random.Generator,
        bias: float = 0.1,
        novice: float = 0.8,
        chunk: int = 25,
        noise_min: float = 0.1,
        noise_max: float = 0.5,
        correlation: float = 0.9,
        expert: Any = None,
    ):
        import warnings

        if expert is not None:  # point-reach's: observation [x, y, goal_x, goal_y], actions (2,)
            self.expert, self._biased, self._act_dim = expert, (slice(0, 2),), 2
        else:
            from metaworld.policies import ENV_POLICY_MAP

            # MetaWorld warns that its experts' gains exceed the [-1, 1] action range; actions are clipped anyway.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high", category=UserWarning)
            key = task if task.endswith("-v3") else task + "-v3"
            if key not in ENV_POLICY_MAP:
                raise DataError(f"MetaWorld has no scripted expert for {task!r}", field="env")
            # the hand and the object positions are what the bias shifts
            self.expert, self._biased, self._act_dim = ENV_POLICY_MAP[key](), (slice(0, 3), slice(18, 21)), 4
        self.rng = rng
        self.bias, self.novice, self.chunk = bias, novice, chunk
        self.noise_min, self.noise_max, self.correlation = noise_min, noise_max, correlation
        self.begin_episode(1.0)

    def begin_episode(self, quality: float) -> None:
        self.quality = float(quality)
        self.offset = self.rng.normal(0.0, self.bias * (1.0 - self.quality), self._biased[0].stop - self._biased[0].start)
        self.t = 0
        self.in_novice = False
        self.novice_action = self.rng.uniform(-1.0, 1.0, self._act_dim)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        bad = 1.0 - self.quality
        if self.t % self.chunk == 0:
            self.in_novice = bool(self.rng.random() < self.novice * bad)
        self.t += 1
        if self.in_novice:
            c = self.correlation
            self.novice_action = c * self.novice_action + np.sqrt(1 - c * c) * self.rng.normal(0.0, 1.0, self._act_dim)
            action = self.novice_action
        else:
            seen = np.asarray(obs, dtype=np.float64).copy()
            for part in self._biased:
                seen[part] += self.offset
            action = self.expert.get_action(seen)
        sigma = self.noise_min + (self.noise_max - self.noise_min) * bad
        return np.clip(action + self.rng.normal(0.0, sigma, self._act_dim), -1.0, 1.0).astype(np.float32)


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


def rollout(
    env: gym.Env,
    policy: Policy,
    n_episodes: int | None = None,
    n_steps: int | None = None,
    begin_episode: Callable[[int], None] | None = None,
    progress: bool = False,
    desc: str = "collect",
) -> list[dict[str, np.ndarray]]:
    """Roll out ``policy`` for ``n_episodes`` whole episodes (or until ``n_steps`` transitions, in whole episodes).

    ``env`` must already be seeded (``make_env(name, seed=...)``); ``begin_episode(i)`` is called before episode ``i``.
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


# ---------------------------------------------------------------------------------------------- sources
def _collect_scripted(
    env_name: str, env: gym.Env, n_episodes: int | None, n_steps: int | None, seed: int, progress: bool, kw: dict[str, Any]
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]]:
    point = canonical_name(env_name) == "point-reach"
    if env_suite(env_name) != "metaworld" and not point:
        raise DataError(
            f"source 'scripted' needs a MetaWorld task or point-reach (scripted experts); {env_name!r} is neither; "
            "use source='sac' or 'policy'",
            field="source",
        )
    rng = np.random.default_rng(seed)
    sched = {"jitter": 0.15, "power": SCRIPTED_POWER.get(env_name, 1.0)}
    sched.update({k: kw.pop(k) for k in ("jitter", "power") if k in kw})
    mix_keys = ("bias", "novice", "chunk", "noise_min", "noise_max", "correlation")
    mix_kw = {k: kw.pop(k) for k in mix_keys if k in kw}
    _no_unknown(kw, "scripted")
    if point:
        from sb3_pref.envs.point import PointReachExpert

        mix_kw["expert"] = PointReachExpert(env.unwrapped.step_size)
    mixture = ScriptedMixture(canonical_name(env_name), rng, **mix_kw)
    n_eps = n_episodes if n_episodes is not None else -(-n_steps // _episode_steps(env))  # type: ignore[operator]
    quality = quality_schedule(n_eps, rng, **sched)
    episodes = rollout(
        env,
        mixture,
        n_episodes=n_eps,
        begin_episode=lambda i: mixture.begin_episode(quality[i]),
        progress=progress,
        desc=f"scripted {env_name}",
    )
    params = {
        "schedule": sched,
        "mixture": {k: getattr(mixture, k) for k in mix_keys},
        "quality": [round(float(q), 4) for q in quality],
    }
    return episodes, params


def _collect_sac(
    env: gym.Env, n_steps: int, seed: int, progress: bool, kw: dict[str, Any]
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]]:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList

    sac_kw = dict(kw.pop("sac_kwargs", None) or {})
    until_success = kw.pop("until_success", None)
    window = kw.pop("success_window", 10)
    keep_last = kw.pop("keep_last", None)
    threads = kw.pop("torch_threads", 1)
    _no_unknown(kw, "sac")
    if until_success is not None and not (isinstance(until_success, (int, float)) and 0.0 < until_success <= 1.0):
        raise DataError(f"must be a success fraction in (0, 1], got {until_success!r}", field="until_success")
    for name, value in (("success_window", window), ("keep_last", keep_last), ("torch_threads", threads)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise DataError(f"must be a positive integer, got {value!r}", field=name)
    sac_kw.setdefault("learning_starts", min(1000, max(1, n_steps // 10)))
    sac_kw.setdefault("buffer_size", max(n_steps, 1))
    sac_kw.setdefault("device", "cpu")
    recorder = _Recorder(env)
    # The buffer is a function of the seed only at a fixed torch thread count: matmuls split their sums by thread,
    # so SAC's first updates differ in the last bits and its episodes part (walker-walk, 1 against 2 threads: from
    # step 403 on; the same count twice: the same bytes).
    threads_before = torch.get_num_threads()
    if threads is not None:  # None: the caller's count, as it stands
        torch.set_num_threads(int(threads))
    # Our own bar, not SB3's progress_bar=True (rich, which shows nothing when stderr is not a terminal).
    bar = _progress_bar(n_steps, f"sac {_env_id(env)}", progress, unit="step")
    try:
        model = SAC("MlpPolicy", recorder, seed=seed, verbose=0, **sac_kw)
        callbacks = [_sac_progress_callback(bar, recorder)] if progress else []
        stop = None
        if until_success is not None:
            stop = _stop_at_success(recorder, float(until_success), int(window))
            callbacks.append(stop)
        model.learn(total_timesteps=n_steps, callback=CallbackList(callbacks) if callbacks else None)
    finally:
        bar.close()
        torch.set_num_threads(threads_before)
    params: dict[str, Any] = {
        "sac": {k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in sac_kw.items()},
        "torch_threads": int(threads if threads is not None else threads_before),
    }
    episodes = recorder.finished_episodes()
    if stop is not None:
        params["until_success"] = {"target": float(until_success), "window": int(window), "reached": stop.reached,
                                   "stopped_at_step": int(model.num_timesteps)}  # fmt: skip
    if keep_last is not None:  # the newest whole episodes holding at most keep_last transitions (a FIFO buffer's)
        total, first = 0, len(episodes)
        while first > 0 and total + len(episodes[first - 1]["rewards"]) <= keep_last:
            first -= 1
            total += len(episodes[first]["rewards"])
        episodes = episodes[first:]
        params["keep_last"] = int(keep_last)
        if not episodes:
            raise DataError(f"keeps no whole episode (episodes are longer than {keep_last} steps)", field="keep_last")
    return episodes, params


def _stop_at_success(recorder: _Recorder, target: float, window: int) -> Any:
    """An SB3 callback that stops SAC once the success fraction of its last ``window`` finished episodes reaches
    ``target`` (LiRE's datasets: SAC's replay buffer up to a medium success rate). ``reached`` says whether it did."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAtSuccess(BaseCallback):
        def __init__(self) -> None:
            super().__init__(verbose=0)
            self.reached = False

        def _on_step(self) -> bool:
            dones = self.locals.get("dones")
            if dones is None or not np.any(dones):
                return True
            ended = recorder.episodes[:-1]  # the VecEnv has reset: the last episode is the new one
            if len(ended) < window:
                return True
            recent = [any(ep["successes"]) for ep in ended[-window:]]
            self.reached = float(np.mean(recent)) >= target
            return not self.reached

    return StopAtSuccess()


def _env_id(env: gym.Env) -> str:
    return env.spec.id if env.spec is not None else type(env.unwrapped).__name__


def _sac_progress_callback(bar: Any, recorder: _Recorder) -> Any:
    """An SB3 callback that moves ``bar`` one step per environment step, with the number of finished episodes and
    their success fraction as its postfix. It reads what the recorder holds and draws no random numbers, so the
    collected dataset does not depend on whether the bar is shown."""
    from stable_baselines3.common.callbacks import BaseCallback

    class SACProgress(BaseCallback):
        def __init__(self) -> None:
            super().__init__(verbose=0)
            self.n_episodes = self.n_success = 0

        def _on_step(self) -> bool:
            dones = self.locals.get("dones")
            if dones is not None and np.any(dones):
                # SB3's VecEnv has already reset the env: the recorder's last episode is the new one
                ended = recorder.episodes[self.n_episodes : len(recorder.episodes) - 1]
                self.n_episodes += len(ended)
                self.n_success += sum(any(ep["successes"]) for ep in ended)
                bar.set_postfix(episodes=self.n_episodes, success=f"{self.n_success / self.n_episodes:.2f}",
                                refresh=False)  # fmt: skip
            bar.update(self.training_env.num_envs if self.training_env is not None else 1)
            return True

    return SACProgress()


def _load_policy(policy: Any, env: gym.Env, seed: int, deterministic: bool) -> tuple[Policy, str]:
    if policy is None or (isinstance(policy, str) and policy == "random"):
        space = env.action_space
        space.seed(seed)
        return (lambda obs: space.sample()), "random"
    if isinstance(policy, (str, os.PathLike)):
        model, name = _load_sb3_model(Path(policy)), Path(policy).stem
    elif hasattr(policy, "predict"):
        model, name = policy, type(policy).__name__
    elif callable(policy):
        return policy, getattr(policy, "__name__", type(policy).__name__)
    else:
        raise DataError(
            f"policy must be 'random', a path to an SB3 .zip, a model or a callable; got {policy!r}", field="policy"
        )
    if hasattr(model, "set_random_seed"):
        model.set_random_seed(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=deterministic)[0]

    return act, name


def _load_sb3_model(path: Path) -> Any:
    """Load an SB3 zip with the algorithm class its policy class belongs to, else try the common ones."""
    import importlib

    from stable_baselines3.common.save_util import load_from_zip_file

    if not path.exists():
        raise FileNotFoundError(f"policy file {path} not found")
    candidates: list[Any] = []
    try:
        data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
        module = getattr((data or {}).get("policy_class"), "__module__", "")
        package = module.rsplit(".", 1)[0] if module.endswith(".policies") else ""
        if package:
            mod = importlib.import_module(package)
            candidates += [getattr(mod, n) for n in dir(mod) if n.upper() == package.rsplit(".", 1)[-1].upper()]
    except Exception as exc:  # fall back to trying each algorithm below
        first_error: Exception | None = exc
    else:
        first_error = None
    import stable_baselines3 as sb3

    candidates += [getattr(sb3, n) for n in ("SAC", "TD3", "PPO", "A2C", "DDPG", "DQN")]
    errors = []
    for cls in candidates:
        try:
            return cls.load(path, device="cpu")
        except Exception as exc:
            errors.append(f"{cls.__name__}: {exc}")
    detail = "; ".join(errors[:3]) or str(first_error)
    raise DataError(f"cannot load an SB3 model from this file ({detail})", path, "policy")


def _policy_cache_key(policy: Any) -> str | None:
    """``"random"``, or a zip's path and content hash (a retrained zip is a new dataset); None for objects."""
    if policy is None or (isinstance(policy, str) and policy == "random"):
        return "random"
    if isinstance(policy, (str, os.PathLike)):
        path = Path(policy)
        if not path.exists():
            raise FileNotFoundError(f"policy file {path} not found")
        return f"{path.resolve()}#{hashlib.sha1(path.read_bytes()).hexdigest()[:12]}"
    return None


# The source-specific keywords of collect_dataset (**kw), per source: the config checks them before any stage.
SOURCE_KEYWORDS: dict[str, tuple[str, ...]] = {
    "scripted": ("jitter", "power", "bias", "novice", "chunk", "noise_min", "noise_max", "correlation"),
    "sac": ("sac_kwargs",),
    "policy": (),
}


def _no_unknown(kw: dict[str, Any], source: str) -> None:
    if kw:
        raise TypeError(f"collect_dataset(source={source!r}) got unexpected keyword arguments {sorted(kw)}")


def _episode_steps(env: gym.Env) -> int:
    spec_steps = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
    try:
        steps = env.get_wrapper_attr("_max_episode_steps")
    except AttributeError:
        steps = spec_steps
    return int(steps or 1000)


# ---------------------------------------------------------------------------------------------- cache and card
def dataset_path(
    env_name: str, source: str, n_episodes: int | None, n_steps: int | None, seed: int, extra: dict[str, Any] | None = None
) -> Path:
    """Cache location: ``<data_root>/datasets/<env>/<source>-e<N>|n<steps>-s<seed>[-<hash of extra>].npz``."""
    size = f"e{n_episodes}" if n_episodes is not None else f"n{n_steps}"
    stem = f"{source}-{size}-s{seed}"
    if extra:
        digest = hashlib.sha1(json.dumps(extra, sort_keys=True, default=str).encode()).hexdigest()[:8]
        stem += f"-{digest}"
    return data_root() / "datasets" / canonical_name(env_name) / f"{stem}.npz"


def card_path(npz_path: str | os.PathLike) -> Path:
    p = Path(npz_path)
    return p.with_name(p.name[: -len(".npz")] + ".card.json" if p.name.endswith(".npz") else p.name + ".card.json")


def dataset_card(dataset: OfflineDataset) -> dict[str, Any]:
    """The card: ``OfflineDataset.summary()`` plus the collection metadata (without per-episode lists)."""
    meta = {k: v for k, v in dataset.metadata.items() if k != "params"}
    params = dict(dataset.metadata.get("params", {}))
    params.pop("quality", None)
    return {**dataset.summary(), **meta, "params": params}


def write_card(dataset: OfflineDataset, npz_path: str | os.PathLike, **extra: Any) -> Path:
    """The dataset's card (``<name>.json`` beside the ``.npz``): its summary, plus ``extra`` (e.g. the collection
    time, which stays out of the ``.npz`` so that the same seed gives the same bytes)."""
    path = card_path(npz_path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**dataset_card(dataset), **extra}, indent=2, default=str) + "\n")
    return path


def format_card(card: dict[str, Any]) -> str:
    r = card["return"]
    return (
        f"{card.get('env')} [{card.get('source')}, seed {card.get('seed')}]: {card['episodes']} episodes, "
        f"{card['transitions']} transitions, return min/median/max {r['min']:.1f}/{r['median']:.1f}/{r['max']:.1f}, "
        f"success fraction {card['success_fraction']:.3f}"
    )


# ---------------------------------------------------------------------------------------------- entry point
def _check_sizes(n_episodes: Any, n_steps: Any) -> None:
    if n_episodes is not None and n_steps is not None:
        raise ValueError("give n_episodes or n_steps, not both")
    for name, value in (("n_episodes", n_episodes), ("n_steps", n_steps)):
        if value is not None and (not isinstance(value, (int, np.integer)) or value < 1):
            raise DataError(f"must be a positive integer, got {value!r}", field=name)


def _check_runs(runs: Any, source: str) -> int:
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise DataError(f"must be a positive integer, got {runs!r}", field="runs")
    if runs > 1 and source != "sac":
        raise DataError(f"only applies to source 'sac', not {source!r}", field="runs")
    return int(runs)


def _concatenate_runs(
    env_name: str, path: Path, runs: int, seed: int, n_episodes: int | None, n_steps: int | None, progress: bool,
    env_kwargs: dict[str, Any], verbose: bool, kw: dict[str, Any],
) -> OfflineDataset:
    """``runs`` SAC runs (seeds ``seed``, ``seed + 1``, ...), their buffers one after another (LiRE's datasets: 3
    SAC runs per task). Each run is a cached dataset of its own, so a killed collection restarts at the run it was
    in, and the same seeds give the same bytes."""
    start = time.perf_counter()
    parts = []
    for k in range(runs):
        if verbose:
            print(f"SAC run {k + 1}/{runs} (seed {seed + k})")
        parts.append(collect_dataset(env_name, "sac", n_episodes, n_steps, seed + k, progress=progress,
                                     env_kwargs=env_kwargs, verbose=verbose, **kw))  # fmt: skip
    metadata = {k: v for k, v in parts[0].metadata.items() if k not in ("name", "seed", "params")}
    metadata.update(name=path.stem, seed=seed, run_seeds=[seed + k for k in range(runs)],
                    params={"runs": [p.metadata["params"] for p in parts]})  # fmt: skip
    return _save(OfflineDataset.concatenate(parts, metadata), path, start, verbose, f" ({runs} SAC runs)")


def _save(dataset: OfflineDataset, path: Path, start: float, verbose: bool, what: str = "") -> OfflineDataset:
    dataset.save(path, force=True)
    # The time goes into the card, not the .npz: the same seed gives the same bytes.
    write_card(dataset, path, collect_seconds=round(time.perf_counter() - start, 1))
    if verbose:
        print(f"Saved dataset {path}{what}")
        print(format_card(dataset_card(dataset)))
    return dataset


def collect_dataset(
    env_name: str,
    source: str | None = None,
    n_episodes: int | None = None,
    n_steps: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    force: bool = False,
    progress: bool = True,
    *,
    policy: Any = None,
    deterministic: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    verbose: bool = True,
    **kw: Any,
) -> OfflineDataset:
    """Collect (or load from the cache) an offline dataset of ``env_name``.

    :param source: ``"scripted"`` (MetaWorld default), ``"sac"`` (default elsewhere) or ``"policy"``.
    :param n_episodes: number of whole episodes (scripted default 300, policy 100); or give ``n_steps``
        (sac default 100,000; scripted/policy round up to whole episodes).
    :param seed: seeds the env, the mixture/SAC/policy RNGs: the same seed gives identical arrays.
    :param out: write here instead of the cache; an existing file raises ``FileExistsError`` unless ``force``.
    :param force: collect again and overwrite.
    :param policy: for ``source="policy"``: ``"random"``, a path to an SB3 zip, a loaded model or a callable.
    :param deterministic: for SB3 policies, roll out deterministic actions.
    :param env_kwargs: passed to ``make_env`` (e.g. ``max_episode_steps``, ``obs_order``).
    :param kw: ``scripted``: ``bias, novice, chunk, noise_min, noise_max, correlation`` (``ScriptedMixture``) and
        ``jitter, power`` (``quality_schedule``); ``sac``: ``sac_kwargs`` (passed to ``SAC``), ``until_success``
        (stop once the last ``success_window`` episodes, default 10, succeed at this fraction; ``n_steps`` is then
        the cap: LiRE's "SAC replay buffer up to ~50 % success") and ``keep_last`` (keep the newest whole episodes
        holding at most this many transitions, as a FIFO replay buffer of that size would) and ``runs`` (this many
        SAC runs, seeds ``seed``, ``seed + 1``, ..., each of ``n_steps`` and cached on its own, their buffers
        concatenated in seed order as LiRE's files hold 3 runs; ``force`` rewrites the output, not the cached runs)
        and ``torch_threads`` (SAC's torch threads, default 1: the buffer depends on the thread count, so a fixed
        count makes it the seed's on any machine; restored afterwards; None keeps the caller's).
    """
    suite = env_suite(env_name)
    env_name_c = canonical_name(env_name)
    if source is None:
        source = "scripted" if suite == "metaworld" else "sac"
    if source not in SOURCES:
        raise DataError(f"unknown source {source!r}; expected one of {SOURCES}", field="source")
    _check_sizes(n_episodes, n_steps)
    if n_episodes is None and n_steps is None:
        if source == "sac":
            n_steps = DEFAULT_SAC_STEPS
        else:
            n_episodes = DEFAULT_EPISODES[source]
    runs = _check_runs(kw.pop("runs", 1), source)
    env_kwargs = dict(env_kwargs or {})
    policy_key = _policy_cache_key(policy) if source == "policy" else None
    extra = {
        k: v
        for k, v in {
            **kw,
            "runs": runs if runs > 1 else None,
            "env_kwargs": env_kwargs,
            "policy": None if policy_key == "random" else policy_key,
            "deterministic": deterministic if source == "policy" else None,
        }.items()
        if v
    }

    if out is not None:
        path = Path(out)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        if path.exists() and not force:
            raise FileExistsError(f"{path} already exists; pass force=True (--force on the command line) to overwrite it")
    else:
        if source == "policy" and policy_key is None:
            raise DataError("a policy object cannot be cached; pass out=PATH", field="policy")
        path = dataset_path(env_name_c, source, n_episodes, n_steps, seed, extra)
        if path.exists() and not force:
            dataset = OfflineDataset.load(path)
            if verbose:
                print(f"Loaded cached dataset {path}")
                print(format_card(dataset_card(dataset)))
            return dataset

    if runs > 1:
        return _concatenate_runs(env_name, path, runs, seed, n_episodes, n_steps, progress, env_kwargs, verbose, kw)
    start = time.perf_counter()
    env = make_env(env_name, seed=seed, **env_kwargs)
    flattened = not isinstance(env.observation_space, gym.spaces.Box)
    if flattened:
        # Dict observations (e.g. gymnasium-robotics goal envs) are stored flat, in gymnasium's key order.
        env = gym.wrappers.FlattenObservation(env)
    env, state_recorder = _PhysicsStateRecorder.wrap(env, suite)
    try:
        if source == "scripted":
            episodes, params = _collect_scripted(env_name_c, env, n_episodes, n_steps, seed, progress, kw)
        elif source == "sac":
            steps = n_steps if n_steps is not None else n_episodes * _episode_steps(env)  # type: ignore[operator]
            episodes, params = _collect_sac(env, steps, seed, progress, kw)
        else:
            _no_unknown(kw, "policy")
            act, name = _load_policy(policy, env, seed, deterministic)
            episodes = rollout(
                env, act, n_episodes=n_episodes, n_steps=n_steps, progress=progress, desc=f"policy {env_name_c}"
            )
            params = {"policy": name, "deterministic": deterministic}
        obs_keys = env.get_wrapper_attr("obs_keys") if env.has_wrapper_attr("obs_keys") else None
        episode_steps = _episode_steps(env)
        physics_meta = _PhysicsStateRecorder.attach_to(state_recorder, episodes)
    finally:
        env.close()

    import sb3_pref

    metadata: dict[str, Any] = {
        "name": path.stem,
        "env": env_name_c,
        "suite": suite,
        "source": source,
        "seed": seed,
        "n_episodes": n_episodes,
        "n_steps": n_steps,
        "max_episode_steps": episode_steps,
        "env_kwargs": env_kwargs,
        "params": params,
        "sb3_pref_version": sb3_pref.__version__,
    }
    if flattened:
        metadata["obs_flattened"] = True
    metadata.update(physics_meta)  # {"physics_state": layout} where the states were recorded
    if obs_keys is not None:
        metadata["obs_order"] = env_kwargs.get("obs_order", "dm_control")
        metadata["obs_keys"] = [[k, n] for k, n in obs_keys]
    return _save(OfflineDataset.from_episodes(episodes, metadata=metadata), path, start, verbose)
