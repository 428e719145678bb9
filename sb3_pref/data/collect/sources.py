"""The sources of a dataset: ``scripted`` (MetaWorld's experts mixed with novice behaviour, ``ScriptedMixture``),
``sac`` (SB3 SAC's replay buffer) and ``policy`` (an SB3 model zip, a loaded model, or ``"random"``)."""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.algos.sac import SAC as FusedSAC
from sb3_pref.data.collect import checkpoint
from sb3_pref.data.collect.rollouts import (
    Policy,
    _episode_steps,
    _PhysicsStateRecorder,
    _progress_bar,
    _Recorder,
    _resume_bar,
)
from sb3_pref.envs.make import canonical_name, env_suite
from sb3_pref.envs.point import PointReachExpert
from sb3_pref.precision import arithmetic
from sb3_pref.utils import DataError


SOURCES = ("scripted", "sac", "policy")
SAC_UPDATES = ("fused", "sb3")  # source "sac": the fused SAC update (sb3_pref.algos.sac) or SB3's own train()

# Default sizes (see docs/datasets.md for why).
DEFAULT_EPISODES = {"scripted": 300, "policy": 100}

DEFAULT_SAC_STEPS = 100_000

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
        novice, noise = self._draw()
        if novice is not None:
            action = novice
        else:
            seen = np.asarray(obs, dtype=np.float64).copy()
            for part in self._biased:
                seen[part] += self.offset
            action = self.expert.get_action(seen)
        return np.clip(action + noise, -1.0, 1.0).astype(np.float32)

    def _draw(self) -> tuple[np.ndarray | None, np.ndarray]:
        """One step's random draws: the novice action (None: the expert acts) and the action noise. They do not
        depend on the observation, so ``skip_episode`` can draw an episode's worth without an env."""
        bad = 1.0 - self.quality
        if self.t % self.chunk == 0:
            self.in_novice = bool(self.rng.random() < self.novice * bad)
        self.t += 1
        novice = None
        if self.in_novice:
            c = self.correlation
            self.novice_action = c * self.novice_action + np.sqrt(1 - c * c) * self.rng.normal(0.0, 1.0, self._act_dim)
            novice = self.novice_action
        sigma = self.noise_min + (self.noise_max - self.noise_min) * bad
        return novice, self.rng.normal(0.0, sigma, self._act_dim)

    def skip_episode(self, quality: float, n_steps: int) -> None:
        """Draw what an episode of ``n_steps`` steps at ``quality`` draws, without playing it."""
        self.begin_episode(quality)
        for _ in range(n_steps):
            self._draw()

# ---------------------------------------------------------------------------------------------- sources
@dataclass
class EpisodePlan:
    """The episodes a source plays in a seeded env: ``rollout(env, policy, n_episodes, begin_episode=...)``.

    ``skip(i, n_steps)`` draws what episode ``i`` draws on the policy's side when it lasts ``n_steps``, without an
    env, and ``rng_state()`` is that side's random state (None: unknown): a worker starting at episode ``k`` skips
    the first ``k`` (``sb3_pref.data.collect.parallel``).
    """

    n_episodes: int | None
    n_steps: int | None
    policy: Policy
    params: dict[str, Any]
    desc: str
    begin_episode: Callable[[int], None] | None = None
    skip: Callable[[int, int], None] | None = None
    rng_state: Callable[[], Any] = lambda: None


def scripted_plan(
    env_name: str, env: gym.Env, n_episodes: int | None, n_steps: int | None, seed: int, kw: dict[str, Any]
) -> EpisodePlan:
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
        mix_kw["expert"] = PointReachExpert(env.unwrapped.step_size)
    mixture = ScriptedMixture(canonical_name(env_name), rng, **mix_kw)
    n_eps = n_episodes if n_episodes is not None else -(-n_steps // _episode_steps(env))  # type: ignore[operator]
    quality = quality_schedule(n_eps, rng, **sched)
    params = {
        "schedule": sched,
        "mixture": {k: getattr(mixture, k) for k in mix_keys},
        "quality": [round(float(q), 4) for q in quality],
    }
    return EpisodePlan(
        n_eps, None, mixture, params, f"scripted {env_name}",
        begin_episode=lambda i: mixture.begin_episode(quality[i]),
        skip=lambda i, n: mixture.skip_episode(quality[i], n),
        rng_state=lambda: rng.bit_generator.state,
    )  # fmt: skip


def policy_plan(
    env_name: str, env: gym.Env, n_episodes: int | None, n_steps: int | None, seed: int, policy: Any,
    deterministic: bool, kw: dict[str, Any],
) -> EpisodePlan:  # fmt: skip
    _no_unknown(kw, "policy")
    act, name, rng_state = _load_policy(policy, env, seed, deterministic)
    blank = np.zeros(env.observation_space.shape, dtype=env.observation_space.dtype)

    def skip(i: int, n: int) -> None:  # the policy's draws do not depend on the observation
        for _ in range(n):
            act(blank)

    params = {"policy": name, "deterministic": deterministic}
    return EpisodePlan(n_episodes, n_steps, act, params, f"policy {env_name}", skip=skip, rng_state=rng_state)


def episode_plan(
    source: str, env_name: str, env: gym.Env, n_episodes: int | None, n_steps: int | None, seed: int, kw: dict[str, Any],
    policy: Any = None, deterministic: bool = False,
) -> EpisodePlan:  # fmt: skip
    """The plan of source ``scripted`` or ``policy`` (``kw``: the source's keywords, taken out of it)."""
    if source == "scripted":
        return scripted_plan(env_name, env, n_episodes, n_steps, seed, kw)
    return policy_plan(env_name, env, n_episodes, n_steps, seed, policy, deterministic, kw)


_SAC_SET_HERE = frozenset({"self", "policy", "env", "seed", "verbose", "_init_setup_model"})


def sac_card_params(sac_kw: dict[str, Any]) -> dict[str, Any]:
    """SAC's arguments as the dataset card records them (``params.sac``): JSON scalars as they are, the rest as text."""
    return {k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in sac_kw.items()}


def _check_sac_kwargs(sac_kw: dict[str, Any]) -> None:
    """Refuse, before anything runs, a ``sac_kwargs`` key that SAC's constructor lacks or that the collection sets."""
    import inspect

    taken = set(inspect.signature(FusedSAC.__init__).parameters) - _SAC_SET_HERE
    for key in sac_kw:
        if key in _SAC_SET_HERE:
            raise DataError(f"{key!r} is set by the collection itself, not by sac_kwargs", field="sac_kwargs")
        if key not in taken:
            raise DataError(f"SAC has no parameter {key!r}; it takes {', '.join(sorted(taken))}", field="sac_kwargs")


def _collect_sac(
    env: gym.Env, n_steps: int, seed: int, progress: bool, kw: dict[str, Any], origin: float | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]]:
    """``origin``: the perf_counter reading the checkpoints' recorded wall time counts from (None: unknown).
    ``env_kwargs``: the ``make_env`` arguments ``env`` was made with, which a checkpoint records (portable.py
    rebuilds the env from them)."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList

    sac_kw = dict(kw.pop("sac_kwargs", None) or {})
    until_success = kw.pop("until_success", None)
    window = kw.pop("success_window", 10)
    min_steps = kw.pop("success_min_steps", None)
    keep_last = kw.pop("keep_last", None)
    threads = kw.pop("torch_threads", 1)
    update = kw.pop("sac_update", "fused")
    checkpoint_dir = kw.pop("checkpoint_dir", None)
    every = kw.pop("checkpoint_every", None)
    _no_unknown(kw, "sac")
    if update not in SAC_UPDATES:
        raise DataError(f"unknown SAC update {update!r}; expected one of {SAC_UPDATES}", field="sac_update")
    if until_success is not None and not (isinstance(until_success, (int, float)) and 0.0 < until_success <= 1.0):
        raise DataError(f"must be a success fraction in (0, 1], got {until_success!r}", field="until_success")
    if (every is None) != (checkpoint_dir is None):
        raise DataError("checkpoint_every and checkpoint_dir go together", field="checkpoint_every")
    if min_steps is not None and until_success is None:
        raise DataError("success_min_steps needs until_success", field="success_min_steps")
    for name, value in (("success_window", window), ("keep_last", keep_last), ("torch_threads", threads),
                        ("checkpoint_every", every), ("success_min_steps", min_steps)):  # fmt: skip
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise DataError(f"must be a positive integer, got {value!r}", field=name)
    _check_sac_kwargs(sac_kw)
    sac_kw.setdefault("learning_starts", min(1000, max(1, n_steps // 10)))
    sac_kw.setdefault("buffer_size", max(n_steps, 1))
    sac_kw.setdefault("device", "cpu")
    paths = arithmetic()  # the CPU code paths (pinned or not): the bytes depend on them
    physics = env if isinstance(env, _PhysicsStateRecorder) else None
    recorder = _Recorder(env)
    reset_rng = checkpoint.ResetRNG(recorder) if every is not None else None
    # The buffer is a function of the seed only at a fixed torch thread count: matmuls split their sums by thread,
    # so SAC's first updates differ in the last bits and its episodes part (walker-walk, 1 against 2 threads: from
    # step 403 on; the same count twice: the same bytes).
    threads_before = torch.get_num_threads()
    if threads is not None:  # None: the caller's count, as it stands
        torch.set_num_threads(int(threads))
    # Our own bar, not SB3's progress_bar=True (rich, which shows nothing when stderr is not a terminal).
    bar = _progress_bar(n_steps, f"sac {_env_id(env)}", progress, unit="step")
    try:
        # FusedSAC: SB3's SAC with its gradient step fused (the same losses, held to SB3's by tests/test_sac_fused.py)
        sac_cls = FusedSAC if update == "fused" else SAC
        model = sac_cls("MlpPolicy", reset_rng or recorder, seed=seed, verbose=0, **sac_kw)
        callbacks = [_sac_progress_callback(bar, recorder)] if progress else []
        stop = None
        if until_success is not None:
            stop = _stop_at_success(recorder, float(until_success), int(window), int(min_steps or 0))
            callbacks.append(stop)
        if every is None:
            model.learn(total_timesteps=n_steps, callback=CallbackList(callbacks) if callbacks else None)
        else:
            settings = {"env": _env_id(env), "n_steps": int(n_steps), "seed": int(seed), "sac": dict(sac_kw),
                        "sac_update": update, "until_success": until_success, "success_window": int(window),
                        "torch_threads": threads, "checkpoint_every": int(every), "arithmetic": paths,
                        **({"success_min_steps": int(min_steps)} if min_steps else {}),
                        **({"env_kwargs": dict(env_kwargs)} if env_kwargs else {})}  # fmt: skip
            _learn_in_chunks(model, n_steps, int(every), Path(checkpoint_dir), settings, callbacks, stop, recorder,
                             reset_rng, physics, bar, origin)  # fmt: skip
    finally:
        bar.close()
        torch.set_num_threads(threads_before)
    params: dict[str, Any] = {
        "sac": sac_card_params(sac_kw),
        "torch_threads": int(threads if threads is not None else threads_before),
        "arithmetic": paths,
        **({"sac_update": update} if update != "sb3" else {}),  # "sb3": the params (and bytes) of before
    }
    episodes = recorder.finished_episodes()
    if stop is not None:
        params["until_success"] = {"target": float(until_success), "window": int(window), "reached": stop.reached,
                                   "stopped_at_step": int(model.num_timesteps),
                                   **({"min_steps": int(min_steps)} if min_steps else {})}  # fmt: skip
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

def _learn_in_chunks(model: Any, n_steps: int, every: int, folder: Path, settings: dict[str, Any], callbacks: list,
                     stop: Any, recorder: _Recorder, reset_rng: Any, physics: Any, bar: Any,
                     origin: float | None) -> None:  # fmt: skip
    """``model.learn(n_steps)`` as chunks of ``every`` steps with a checkpoint after each (checkpoint.py), resuming
    from the folder's latest checkpoint if it has one. The chunks make the same steps and updates as one call (a
    constant learning rate: SB3's default; a schedule would see each chunk as a whole run); the result is that of
    ``learn(n_steps)``, bit for bit."""
    from stable_baselines3.common.callbacks import CallbackList

    folder.mkdir(parents=True, exist_ok=True)
    ckpt = checkpoint.latest(folder, settings)
    if ckpt is not None:
        checkpoint.restore(ckpt, model, recorder, model.get_env(), reset_rng, physics)
        _resume_bar(bar, model.num_timesteps)
    callback = CallbackList(callbacks) if callbacks else None
    while model.num_timesteps < n_steps:
        chunk = min(every - model.num_timesteps % every, n_steps - model.num_timesteps)
        model.learn(total_timesteps=chunk, callback=callback, reset_num_timesteps=model.num_timesteps == 0)
        if stop is not None and stop.reached:
            break
        if model.num_timesteps < n_steps:
            seconds = None if origin is None else round(time.perf_counter() - origin, 1)
            checkpoint.save(folder, settings, model, recorder, reset_rng, physics, seconds)

def first_success_window(success: np.ndarray, target: float, window: int) -> int | None:
    """The index of the episode that ends the first ``window`` consecutive episodes of which a share of at least
    ``target`` succeed (None: no such window). ``success``: one bool per episode, in order."""
    if len(success) < window:
        return None
    counts = np.convolve(np.asarray(success, dtype=np.float64), np.ones(window), mode="valid")
    hits = np.flatnonzero(counts >= target * window - 1e-9)  # counts[j]: successes of episodes j .. j + window - 1
    return None if hits.size == 0 else int(hits[0] + window - 1)


def _stop_at_success(recorder: _Recorder, target: float, window: int, min_steps: int = 0) -> Any:
    """An SB3 callback that stops SAC once the success fraction of ``window`` consecutive finished episodes has
    reached ``target`` (LiRE's datasets: SAC's replay buffer up to a medium success rate) and at least
    ``min_steps`` steps are done (the later of the two: LiRE's q x 100k and the run's own 50 % point). ``reached``
    says whether it stopped so. A resumed run's new callback reads the restored episodes from the start, so it stops
    where an uninterrupted run does."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAtSuccess(BaseCallback):
        def __init__(self) -> None:
            super().__init__(verbose=0)
            self.reached = False
            self.hit = False  # some window of finished episodes has reached the target
            self.scanned = 0  # finished episodes whose windows have been looked at (0 again after a restore)

        def _on_step(self) -> bool:
            dones = self.locals.get("dones")
            if dones is None or not np.any(dones):
                return True
            ended = recorder.episodes[:-1]  # the VecEnv has reset: the last episode is the new one
            if not self.hit:
                first = max(0, self.scanned - window + 1)  # the windows that end at a newly finished episode
                success = [any(ep["successes"]) for ep in ended[first:]]
                self.hit = first_success_window(success, target, window) is not None
            self.scanned = len(ended)
            self.reached = self.hit and self.num_timesteps >= min_steps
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

def _load_policy(policy: Any, env: gym.Env, seed: int, deterministic: bool) -> tuple[Policy, str, Callable[[], Any]]:
    """The policy as a function of the observation, its name, and its random state (a function; None: unknown)."""
    if policy is None or (isinstance(policy, str) and policy == "random"):
        space = env.action_space
        space.seed(seed)
        return (lambda obs: space.sample()), "random", lambda: space.np_random.bit_generator.state
    if isinstance(policy, (str, os.PathLike)):
        model, name = _load_sb3_model(Path(policy)), Path(policy).stem
    elif hasattr(policy, "predict"):
        model, name = policy, type(policy).__name__
    elif callable(policy):
        return policy, getattr(policy, "__name__", type(policy).__name__), lambda: None
    else:
        raise DataError(
            f"policy must be 'random', a path to an SB3 .zip, a model or a callable; got {policy!r}", field="policy"
        )
    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=deterministic)[0]

    if not hasattr(model, "set_random_seed"):
        return act, name, lambda: None
    model.set_random_seed(seed)

    def rng_state() -> Any:  # what SB3's set_random_seed seeds: torch's, numpy's and the action space's streams
        import torch

        space = model.action_space.np_random.bit_generator.state if model.action_space is not None else None
        return torch.get_rng_state().numpy().tobytes(), np.random.get_state(), space

    return act, name, rng_state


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
