"""Policy evaluation with the paper's protocol: an episode succeeds if ``info["is_success"]`` is true at any step.

Episodes run side by side: every time step, one ``model.predict`` call gives the actions of all live episodes of a
process. With ``n_envs=1`` that is this process; with ``n_envs`` worker processes each worker plays a share of the
episodes with its own copy of the model, independently of the others (or, for a model that cannot be copied, the
workers step their envs in lockstep while this process predicts, one message per worker per time step). Episode
``i`` is reset with its own seed (``seed + i``), so which env slot or process plays it, and which episodes run
beside it, does not change its result: the batched and the one-at-a-time paths give identical
successes, returns and lengths for a deterministic policy (``predict(deterministic=True)`` of this package's
policies computes every row with arithmetic that does not depend on the batch).

Several episodes at once need several env instances. ``evaluate`` takes

- an env made by ``sb3_pref.make_env`` (it records its arguments: copies are made the same way), or a
  ``LearnedRewardWrapper`` around one (copies share its reward model and normalisation constants and never relabel
  its dataset);
- a zero-argument callable that returns a new env (pickled with cloudpickle for worker processes);
- any other ``gym.Env``: it cannot be copied, so its episodes run one at a time in it (same seeds, same results).

A copy of a MetaWorld env takes about a second to build (MetaWorld samples its 50 MT1 tasks), so code that evaluates
repeatedly keeps an ``Evaluator`` (its env copies and worker processes live until ``close()``), as
``BatchedEvalCallback`` does during training.

This module imports neither torch nor Stable-Baselines3 at import time, so worker processes start quickly;
``BatchedEvalCallback`` (an SB3 callback) is created on first access.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import traceback
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

START_METHODS = ("spawn", "forkserver")
WORKER_MODES = ("episodes", "steps")

# Seconds between two progress lines when stderr is not a terminal (as sb3_pref.reward._common.epoch_bar).
PROGRESS_INTERVAL_S = 15.0

EnvSource = gym.Env | Callable[[], gym.Env]


# ---------------------------------------------------------------------------------------------- seeds and copies
def episode_seeds(n_episodes: int, seed: int | None) -> list[int]:
    """The reset seed of each episode: ``seed + i``, or fresh entropy per episode when ``seed`` is None."""
    if seed is None:
        return [int(s) for s in np.random.SeedSequence().generate_state(n_episodes, dtype=np.uint32)]
    return [int(seed) + i for i in range(n_episodes)]


def env_recipe(env: EnvSource) -> Callable[[], gym.Env] | None:
    """A zero-argument callable that makes copies of ``env``, or None if ``env`` cannot be copied.

    ``make_env`` envs carry their recipe (``env.make_env_recipe``); a ``LearnedRewardWrapper`` around a copyable
    env gives one through ``copy_recipe``; a callable is its own recipe. Any other env (another wrapper, an env made
    by hand) is not copyable.
    """
    if isinstance(env, gym.Env):
        recipe = env.__dict__.get("make_env_recipe")  # set on the env make_env returns, not inherited by wrappers
        if recipe is not None:
            return recipe
        wrappers = sys.modules.get("sb3_pref.envs.wrappers")  # not imported: env cannot be a LearnedRewardWrapper
        if wrappers is not None and type(env) is wrappers.LearnedRewardWrapper:
            inner = env_recipe(env.env)
            return None if inner is None else env.copy_recipe(inner)
        return None
    if callable(env):
        return env
    raise TypeError(f"env must be a gymnasium env or a zero-argument callable returning one, got {type(env).__name__}")


def _check_count(name: str, value: Any, allow_none: bool = False) -> None:
    if allow_none and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 1{' or None' if allow_none else ''}, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value!r}")


def _is_vec_env(env: Any) -> bool:
    vec = sys.modules.get("stable_baselines3.common.vec_env")
    return vec is not None and isinstance(env, vec.VecEnv)


class _NoBar:
    """What ``_progress_bar`` returns when no bar is wanted: tqdm is not even imported."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(n_episodes: int, enabled: bool) -> Any:
    """Episodes finished out of ``n_episodes`` on stderr: a tqdm bar on a terminal, else a line every
    ``PROGRESS_INTERVAL_S`` seconds and one at the end."""
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=n_episodes, desc="evaluate", unit="ep", leave=not tty,
                mininterval=0.5 if tty else PROGRESS_INTERVAL_S, dynamic_ncols=tty)  # fmt: skip


# ---------------------------------------------------------------------------------------------- stepping
# A command is (env index, seed, action): action None resets with seed, otherwise the env steps.
# A result is (obs, is_success, reward, done, gt_reward); reward and gt_reward are None after a reset, gt_reward also
# when the env reports no info["gt_reward"].
Command = tuple[int, "int | None", "np.ndarray | None"]
Result = tuple[np.ndarray, bool, "float | None", bool, "float | None"]


def _run_commands(envs: list[gym.Env], commands: list[Command]) -> list[Result]:
    out: list[Result] = []
    for index, seed, action in commands:
        env = envs[index]
        if action is None:
            obs, info = env.reset(seed=seed)
            out.append((obs, bool(info.get("is_success", False)), None, False, None))
        else:
            obs, reward, terminated, truncated, info = env.step(action)
            gt = info.get("gt_reward")
            success = bool(info.get("is_success", False))
            out.append((obs, success, float(reward), bool(terminated or truncated), None if gt is None else float(gt)))
    return out


def _model_payload(model: Any) -> tuple[str, bytes] | None:
    """``model`` as bytes a worker can rebuild it from, or None if it cannot be copied exactly.

    An SB3 algorithm whose ``predict`` is SB3's (``policy.predict``) travels as its policy, a torch module by
    ``torch.save`` (which writes storages shared by several parameters, as IQL's fused layout has, once, and keeps
    that layout, so the copy's actions equal the original's bit for bit); a torch module likewise. Both must be on
    the CPU (a copy on another device would compute other bits). Any other model is cloudpickled.
    """
    torch = sys.modules.get("torch")
    base = sys.modules.get("stable_baselines3.common.base_class")
    if base is not None and isinstance(model, base.BaseAlgorithm):
        offline = sys.modules.get("sb3_pref.algos.common")
        standard = {base.BaseAlgorithm.predict, *([offline.OfflineAlgorithm.predict] if offline else [])}
        if type(model).predict not in standard:
            return None
        model = model.policy
    import cloudpickle

    try:
        if torch is not None and isinstance(model, torch.nn.Module):
            if any(t.device.type != "cpu" for t in [*model.parameters(), *model.buffers()]):
                return None
            import io

            buffer = io.BytesIO()
            torch.save(model, buffer, pickle_module=cloudpickle)  # cloudpickle: a lambda among its attributes is fine
            return "torch", buffer.getvalue()
        return "cloudpickle", cloudpickle.dumps(model)
    except Exception:  # a lock, an open file, a generator...: the workers step, this process predicts
        return None


def _load_model(kind: str, data: bytes) -> Any:
    """The worker's side of ``_model_payload``. The bytes come from the process that started this worker (its
    own model, through a pipe), never from a file or a user, so unpickling them in full is safe."""
    if kind == "torch":
        import io

        import torch

        return torch.load(io.BytesIO(data), weights_only=False)
    import cloudpickle

    return cloudpickle.loads(data)


def _worker_main(conn: Any, payload: bytes) -> None:
    """A worker process: builds env copies from the pickled recipe and runs what it receives: commands of
    lockstep stepping ("run"), or whole episodes with its own copy of the model ("episodes")."""
    try:
        import cloudpickle

        recipe = cloudpickle.loads(payload)
        torch = sys.modules.get("torch")  # imported by the recipe (a reward model): one thread, the main one waits
        if torch is not None:
            torch.set_num_threads(1)
        local = Evaluator(recipe, n_envs=1, torch_threads=None)  # its slots are this worker's envs
        conn.send(("ok", None))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        return
    envs = local._local
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, OSError):  # the main process went away
            break
        try:
            if cmd == "run":
                out: Any = _run_commands(envs, arg)
            elif cmd == "add":
                local._ensure_slots(len(envs) + arg)
                out = len(envs)
            elif cmd == "episodes":
                (kind, data), seeds, deterministic, n_slots = arg
                try:
                    model = _load_model(kind, data)
                except Exception:
                    out = None  # the main process then steps the envs in lockstep and predicts itself
                else:
                    if "torch" in sys.modules:
                        sys.modules["torch"].set_num_threads(1)
                    local._ensure_slots(n_slots)
                    out = (local._evaluate(model, len(seeds), deterministic, seeds, n_slots, _NoBar()), len(envs))
            elif cmd == "close":
                local.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
            conn.send(("ok", out))
        except BaseException:
            conn.send(("error", traceback.format_exc()))


class _Worker:
    def __init__(self, ctx: Any, payload: bytes, index: int):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, payload), daemon=True, name=f"sb3-pref-eval-{index}")
        self.process.start()
        child.close()
        self.n_envs = 0
        self._started = False

    def send(self, cmd: str, arg: Any = None) -> None:
        try:
            self.conn.send((cmd, arg))
        except OSError:  # a message larger than the pipe's buffer meets a worker that has gone: say why it went
            self.recv()  # raises the worker's own error, or that it died
            raise self._died() from None

    def _died(self) -> RuntimeError:
        self.process.join(1)
        return RuntimeError(
            f"evaluation worker {self.process.name} died (exit code {self.process.exitcode}); with the 'spawn' start "
            "method the main script must guard its code with `if __name__ == '__main__':`"
        )

    def recv(self) -> Any:
        if not self._started:  # the start-up message comes before the first answer
            self._started = True
            self.recv()
        try:
            status, value = self.conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if status == "error":
            raise RuntimeError(f"evaluation worker {self.process.name} failed:\n{value}")
        return value

    def close(self) -> None:
        try:
            if self.process.is_alive():
                self.send("close")
                if self.conn.poll(10):
                    self.conn.recv()
        except (OSError, EOFError, RuntimeError):
            pass
        self.process.join(5)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5)
        self.conn.close()


# ---------------------------------------------------------------------------------------------- the evaluator
#: default episode slots per stepping process: the policy forward (~0.2 ms) is then ~5 % of a time step of
#: 8 MetaWorld envs (~0.45 ms each), and building the copies stays cheap
SLOTS_PER_PROCESS = 8


def _summary(
    returns: list[float], lengths: list[int], successes: list[bool], seeds: list[int], gt_returns: list[float] | None
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episode_returns": returns,
        "episode_lengths": lengths,
        "episode_successes": successes,
        "episode_seeds": seeds,
    }
    if gt_returns is not None:
        out["mean_gt_return"] = float(np.mean(gt_returns))
        out["std_gt_return"] = float(np.std(gt_returns))
        out["episode_gt_returns"] = gt_returns
    return out


class Evaluator:
    """Runs evaluation episodes side by side; keeps its env copies (and worker processes) between calls.

    :param env: a ``make_env`` env, a ``LearnedRewardWrapper`` around one, a zero-argument callable returning an env,
        or any other env (not copyable: its episodes run one at a time in it, in this process)
    :param n_envs: 1 steps the envs in this process; ``n > 1`` starts up to ``n`` worker processes (at most one per
        episode slot) that hold the env copies, spread evenly
    :param worker_mode: how ``n > 1`` workers share an evaluation. ``"episodes"`` (default): each worker plays a
        contiguous share of the episodes with its own copy of the model (sent at every call, so it is the current
        one), side by side in its own slots, and the workers run independently; ``"steps"``: the workers step their
        env copies in lockstep and this process predicts every action (one message per worker per time step). A
        model ``"episodes"`` cannot copy exactly (see ``_model_payload``: not picklable, on a GPU, an SB3 model with
        its own ``predict``) is evaluated the ``"steps"`` way. Both give the results of the sequential loop
    :param max_parallel: at most this many episodes side by side (env slots); None: ``SLOTS_PER_PROCESS`` per
        stepping process (in this process, or per worker). ``max_parallel=1`` is the sequential path (one env, one
        episode after the other). More slots only amortise the policy forward further, while each copy of a
        MetaWorld env costs ~1.4 s to build (MetaWorld samples its 50 tasks by resetting the env 51 times)
    :param start_method: ``"spawn"`` or ``"forkserver"`` (multiprocessing start method of the workers)
    :param torch_threads: torch threads of this process during an evaluation (restored afterwards; None: unchanged).
        The policy forwards are matmuls of at most a few hundred rows, faster on one thread, and a multi-threaded
        forward waits for every thread, which on a busy machine can take milliseconds per step

    In this process, the first slot is ``env`` itself (never closed here); the other slots, and every slot of the
    workers, are copies made by the env's recipe. Use as a context manager or call ``close()``.
    """

    def __init__(
        self,
        env: EnvSource,
        n_envs: int = 1,
        max_parallel: int | None = None,
        start_method: str = "spawn",
        torch_threads: int | None = 1,
        worker_mode: str = "episodes",
    ) -> None:
        if _is_vec_env(env):
            raise TypeError("evaluate takes a single gymnasium env, not a VecEnv (SB3's evaluate_policy handles VecEnvs)")
        _check_count("n_envs", n_envs)
        _check_count("max_parallel", max_parallel, allow_none=True)
        _check_count("torch_threads", torch_threads, allow_none=True)
        if start_method not in START_METHODS:
            raise ValueError(f"start_method must be one of {START_METHODS}, got {start_method!r}")
        if worker_mode not in WORKER_MODES:
            raise ValueError(f"worker_mode must be one of {WORKER_MODES}, got {worker_mode!r}")
        self._recipe = env_recipe(env)
        self._env = env if isinstance(env, gym.Env) else None
        self.copyable = self._recipe is not None
        if not self.copyable and (n_envs > 1 or (max_parallel or 1) > 1):
            warnings.warn(
                f"{type(env).__name__} cannot be copied (not made by sb3_pref.make_env, a LearnedRewardWrapper around "
                "one, or a callable): its episodes run one at a time in this process",
                stacklevel=3,
            )
        self.n_envs = int(n_envs) if self.copyable else 1
        self.max_parallel = (None if max_parallel is None else int(max_parallel)) if self.copyable else 1
        self.start_method = start_method
        self.torch_threads = torch_threads
        self.worker_mode = worker_mode
        self._local: list[gym.Env] = []  # in-process slots
        self._workers: list[_Worker] = []
        self._slots: list[tuple[int, int]] = []  # worker slots: (worker, index in the worker)
        self._payload: bytes | None = None  # the pickled recipe
        self._closed = False

    # ------------------------------------------------------------------ slots
    def n_slots(self, n_episodes: int) -> int:
        """How many episodes of an ``n_episodes`` call run side by side."""
        limit = SLOTS_PER_PROCESS * self.n_envs if self.max_parallel is None else self.max_parallel
        return min(limit, n_episodes)

    def _ensure_slots(self, n: int) -> None:
        if self._closed:
            raise RuntimeError("this Evaluator is closed")
        if self.n_envs == 1:
            while len(self._local) < n:
                first = not self._local and self._env is not None
                self._local.append(self._env if first else self._recipe())  # type: ignore[misc]
            return
        self._start_workers(min(self.n_envs, n))  # at most one worker per slot; more as later calls need them
        added = [0] * len(self._workers)
        while len(self._slots) < n:  # a new slot goes to the worker with the fewest envs
            w = min(range(len(self._workers)), key=lambda i: self._workers[i].n_envs + added[i])
            self._slots.append((w, self._workers[w].n_envs + added[w]))
            added[w] += 1
        for worker, k in zip(self._workers, added, strict=True):
            if k:
                worker.send("add", k)
        for worker, k in zip(self._workers, added, strict=True):
            if k:
                worker.n_envs = worker.recv()

    def _start_workers(self, n: int) -> None:
        if len(self._workers) < n:
            import cloudpickle

            if self._payload is None:
                self._payload = cloudpickle.dumps(self._recipe)
            ctx = mp.get_context(self.start_method)
            self._workers += [_Worker(ctx, self._payload, i) for i in range(len(self._workers), n)]

    def _run(self, commands: list[tuple[int, int | None, np.ndarray | None]]) -> list[Result]:
        """Run (slot, seed, action) commands; one message per worker."""
        if self.n_envs == 1:
            return _run_commands(self._local, commands)
        per_worker: list[list[Command]] = [[] for _ in self._workers]
        where: list[tuple[int, int]] = []
        for slot, seed, action in commands:
            w, index = self._slots[slot]
            where.append((w, len(per_worker[w])))
            per_worker[w].append((index, seed, action))
        busy = [w for w, cmds in enumerate(per_worker) if cmds]
        for w in busy:
            self._workers[w].send("run", per_worker[w])
        answers = {w: self._workers[w].recv() for w in busy}
        return [answers[w][k] for w, k in where]

    # ------------------------------------------------------------------ evaluation
    def evaluate(
        self,
        model: Any,
        n_episodes: int = 10,
        deterministic: bool = True,
        seed: int | None = None,
        *,
        progress: bool = False,
    ) -> dict[str, Any]:
        """Run ``n_episodes`` episodes of ``model.predict``; episode ``i`` is reset with seed ``seed + i``.

        See ``sb3_pref.evaluate`` for the result and ``progress``.
        """
        _check_count("n_episodes", n_episodes)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        n_episodes = int(n_episodes)
        seeds = episode_seeds(n_episodes, seed)
        n_slots = self.n_slots(n_episodes)
        if self.n_envs > 1 and self.worker_mode == "episodes":
            payload = _model_payload(model)
            if payload is not None:
                bar = _progress_bar(n_episodes, progress)
                try:
                    out = self._evaluate_in_workers(payload, deterministic, seeds, n_slots, bar)
                finally:
                    bar.close()
                if out is not None:
                    return out
            warnings.warn(
                f"{type(model).__name__} cannot be copied to the evaluation workers exactly (see "
                "sb3_pref.evaluation._model_payload): they step the envs in lockstep and this process predicts",
                stacklevel=2,
            )
        self._ensure_slots(n_slots)
        torch = sys.modules.get("torch")
        threads = None if torch is None or self.torch_threads is None else torch.get_num_threads()
        if threads is not None and threads != self.torch_threads:
            torch.set_num_threads(self.torch_threads)  # type: ignore[union-attr]
        try:
            bar = _progress_bar(n_episodes, progress)
            try:
                return self._evaluate(model, n_episodes, deterministic, seeds, n_slots, bar)
            finally:
                bar.close()
        finally:
            if threads is not None and threads != self.torch_threads:
                torch.set_num_threads(threads)  # type: ignore[union-attr]

    def _evaluate_in_workers(
        self, payload: tuple[str, bytes], deterministic: bool, seeds: list[int], n_slots: int, bar: Any
    ) -> dict[str, Any] | None:
        """``worker_mode="episodes"``: worker w plays the w-th contiguous block of the episodes with its copy of the
        model; None if a worker could not rebuild the model (every worker is answered first, so all stay in step)."""
        if self._closed:
            raise RuntimeError("this Evaluator is closed")
        n_workers = min(self.n_envs, n_slots)  # max_parallel caps the episodes at a time over all workers
        self._start_workers(n_workers)
        blocks = [b.tolist() for b in np.array_split(np.arange(len(seeds)), n_workers)]
        slots = [len(b) for b in np.array_split(np.arange(n_slots), n_workers)]  # n_slots in all, never more
        for worker, block, n in zip(self._workers, blocks, slots, strict=False):
            worker.send("episodes", (payload, [seeds[i] for i in block], deterministic, min(n, len(block))))
        parts: list[dict[str, Any] | None] = []
        n_success = n_done = 0
        for worker, block in zip(self._workers, blocks, strict=False):
            answer = worker.recv()
            if answer is None:
                parts.append(None)
                continue
            part, worker.n_envs = answer
            parts.append(part)
            n_done += len(block)
            n_success += sum(part["episode_successes"])
            bar.set_postfix(success=f"{n_success / n_done:.2f}", refresh=False)
            bar.update(len(block))
        if any(part is None for part in parts):
            return None
        merged = {key: [v for part in parts for v in part[key]] for key in parts[0] if key.startswith("episode_")}  # type: ignore[union-attr]
        gt = merged.get("episode_gt_returns") if all("episode_gt_returns" in part for part in parts) else None  # type: ignore[operator]
        return _summary(merged["episode_returns"], merged["episode_lengths"], merged["episode_successes"], seeds, gt)

    def _evaluate(
        self, model: Any, n_episodes: int, deterministic: bool, seeds: list[int], n_slots: int, bar: Any
    ) -> dict[str, Any]:
        returns = [0.0] * n_episodes
        gt_returns = [0.0] * n_episodes
        lengths = [0] * n_episodes
        successes = [False] * n_episodes
        has_gt = True
        episode_of = list(range(n_slots))  # the episode each slot plays
        next_episode = n_slots
        n_done = n_success = 0
        commands: list[tuple[int, int | None, np.ndarray | None]] = [(s, seeds[s], None) for s in range(n_slots)]
        while commands:
            results = self._run(commands)
            live: list[int] = []
            observations: list[np.ndarray] = []
            resets: list[tuple[int, int | None, np.ndarray | None]] = []
            for (slot, _, action), (obs, success, reward, done, gt) in zip(commands, results, strict=True):
                ep = episode_of[slot]
                successes[ep] = successes[ep] or success
                if action is not None:
                    returns[ep] += reward  # type: ignore[operator]
                    if gt is None:
                        has_gt = False
                    else:
                        gt_returns[ep] += gt
                    lengths[ep] += 1
                    if done:
                        n_done += 1
                        n_success += successes[ep]
                        bar.set_postfix(success=f"{n_success / n_done:.2f}", refresh=False)
                        bar.update(1)
                        if next_episode < n_episodes:
                            episode_of[slot] = next_episode
                            resets.append((slot, seeds[next_episode], None))
                            next_episode += 1
                        continue
                live.append(slot)
                observations.append(obs)
            commands = resets
            if live:
                actions = self._predict(model, observations, deterministic, batched=n_slots > 1)
                commands += [(slot, None, action) for slot, action in zip(live, actions, strict=True)]
        return _summary(returns, lengths, successes, seeds, gt_returns if has_gt else None)

    @staticmethod
    def _predict(model: Any, observations: list[np.ndarray], deterministic: bool, batched: bool) -> list[np.ndarray]:
        if not batched:  # one slot: the single observation, as a plain loop calls predict
            action = model.predict(observations[0], deterministic=deterministic)
            return [action[0] if isinstance(action, tuple) else action]
        action = model.predict(np.stack(observations), deterministic=deterministic)
        actions = np.asarray(action[0] if isinstance(action, tuple) else action)
        if actions.ndim < 1 or actions.shape[0] != len(observations):
            raise ValueError(
                f"model.predict returned shape {actions.shape} for a batch of {len(observations)} observations; "
                "evaluation steps episodes side by side and needs a predict that takes a batch (SB3 models do); "
                "pass max_parallel=1 to run one episode at a time"
            )
        return list(actions)

    # ------------------------------------------------------------------ clean-up
    def close(self) -> None:
        """Stop the workers and close the env copies (not the env given to the constructor)."""
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            worker.close()
        for env in self._local:
            if env is not self._env:
                env.close()
        self._workers, self._slots, self._local = [], [], []

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            for worker in self.__dict__.get("_workers", []):
                if worker.process.is_alive():
                    worker.process.terminate()
        except Exception:
            pass


def evaluate(
    model: Any,
    env: EnvSource | Evaluator,
    n_episodes: int = 10,
    deterministic: bool = True,
    seed: int | None = None,
    *,
    n_envs: int = 1,
    max_parallel: int | None = None,
    start_method: str = "spawn",
    worker_mode: str = "episodes",
    progress: bool = False,
) -> dict[str, Any]:
    """Run ``n_episodes`` episodes of ``model.predict`` in copies of ``env``, side by side.

    Episode ``i`` is reset with seed ``seed + i`` (``seed=None``: a fresh random seed per episode, returned in
    ``episode_seeds``), so its result does not depend on the episodes beside it: ``max_parallel=1`` (one env, one
    episode after another), all episodes at once (default) and ``n_envs`` worker processes give identical results
    with a deterministic policy. Every time step makes one ``model.predict`` call on the observations of all live
    episodes (a single observation when only one slot runs).

    :param env: a ``make_env`` env, a ``LearnedRewardWrapper`` around one, a zero-argument callable returning an env,
        or an ``Evaluator`` (kept open); any other env cannot be copied and plays its episodes one at a time
    :param n_envs: 1: step the envs in this process; ``n > 1``: in ``n`` worker processes (spawned, then closed;
        keep an ``Evaluator`` to reuse them), each playing a share of the episodes with its own copy of the model
        (``worker_mode="episodes"``) or stepping its envs in lockstep (``"steps"``; see ``Evaluator``)
    :param max_parallel: at most this many episodes side by side (None: 8 per stepping process, see ``Evaluator``)
    :param progress: show the episodes finished out of ``n_episodes`` (and their success fraction) on stderr: a bar
        on a terminal, else a line every ``PROGRESS_INTERVAL_S`` (15) seconds and one at the end; no effect on results
    Returns ``success_rate``, ``mean_return``, ``std_return`` (of the reward ``env`` returns),
    ``episode_returns``, ``episode_lengths``, ``episode_successes``, ``episode_seeds``; when the env reports
    ``info["gt_reward"]`` (a ``LearnedRewardWrapper``) also ``mean_gt_return``, ``std_gt_return`` and
    ``episode_gt_returns``.
    """
    if isinstance(env, Evaluator):
        return env.evaluate(model, n_episodes, deterministic, seed, progress=progress)
    if _is_vec_env(env):
        raise TypeError("evaluate takes a single gymnasium env, not a VecEnv (SB3's evaluate_policy handles VecEnvs)")
    _check_count("n_episodes", n_episodes)
    with Evaluator(
        env, n_envs=n_envs, max_parallel=max_parallel, start_method=start_method, worker_mode=worker_mode
    ) as evaluator:
        return evaluator.evaluate(model, n_episodes, deterministic, seed, progress=progress)


def default_n_envs(env_name: str | None = None) -> int:
    """``n_eval_envs: auto``: 1 (in-process) for the ``gym`` suite (cheap steps, where messages to workers cost more
    than they save) or on one CPU; else 2 worker processes, which step the MuJoCo envs on two cores while the
    trainer waits (on a machine whose cores other jobs hold they were slower than in-process: docs/zoo.md#evaluation)."""
    if env_name is not None:
        from sb3_pref.envs.make import env_suite

        if env_suite(env_name) == "gym":
            return 1
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 1 if cpus < 2 else 2


# ---------------------------------------------------------------------------------------------- the callback
def _make_callback_class() -> type:
    from stable_baselines3.common.callbacks import BaseCallback

    class BatchedEvalCallback(BaseCallback):
        """SB3's ``EvalCallback`` on the batched evaluator: every ``eval_freq`` calls (gradient steps of the offline
        algorithms) it evaluates ``n_eval_episodes`` episodes and writes ``<log_path>/evaluations.npz`` in
        ``EvalCallback``'s format (``timesteps``, ``results`` and ``ep_lengths`` of shape (n_evals, n_episodes),
        ``successes``), logs ``eval/mean_reward``, ``eval/mean_ep_length``, ``eval/success_rate``.

        Every evaluation plays the same episodes: episode ``i`` is reset with seed ``seed + i`` (EvalCallback's env
        continues its RNG, so each of its evaluations sees other start states). Successive evaluations of the
        learning curve then differ by the policy only.

        :param eval_env: an env or recipe as ``evaluate`` takes, or an ``Evaluator`` (then it is not closed here)
        :param verbose: 1: print each evaluation's results; 2: also a bar of the episodes finished during it
        :param n_envs, max_parallel: as ``evaluate``; the workers start at the first evaluation and stay up until
            the end of training (``on_training_end`` closes an evaluator this callback made)
        :param best_model_save_path: save the model as ``<path>/best_model.zip`` whenever an evaluation beats the
            best mean return so far (``EvalCallback``'s rule)
        :param after_eval: called as ``after_eval(num_timesteps, scores)`` after every evaluation; returning False
            stops training (a hyperparameter search's pruner)
        """

        def __init__(
            self,
            eval_env: EnvSource | Evaluator,
            n_eval_episodes: int = 5,
            eval_freq: int = 10_000,
            log_path: str | os.PathLike | None = None,
            deterministic: bool = True,
            seed: int | None = 0,
            n_envs: int = 1,
            max_parallel: int | None = None,
            verbose: int = 1,
            best_model_save_path: str | os.PathLike | None = None,
            after_eval: Any = None,
        ) -> None:
            super().__init__(verbose=verbose)
            self.after_eval = after_eval
            self.stopped = False
            self.best_model_save_path = None if best_model_save_path is None else os.fspath(best_model_save_path)
            _check_count("n_eval_episodes", n_eval_episodes)
            self.owns_evaluator = not isinstance(eval_env, Evaluator)
            self.evaluator = Evaluator(eval_env, n_envs, max_parallel) if self.owns_evaluator else eval_env
            self.n_eval_episodes = int(n_eval_episodes)
            self.eval_freq = int(eval_freq)
            self.deterministic = deterministic
            self.seed = seed
            self.log_path = None if log_path is None else os.path.join(os.fspath(log_path), "evaluations")
            self.best_mean_reward = -np.inf
            self.last_mean_reward = -np.inf
            self.last_scores: dict[str, Any] | None = None
            self.evaluations_timesteps: list[int] = []
            self.evaluations_results: list[list[float]] = []
            self.evaluations_length: list[list[int]] = []
            self.evaluations_successes: list[list[bool]] = []

        def _init_callback(self) -> None:
            if self.log_path is not None:
                os.makedirs(os.path.dirname(self.log_path), exist_ok=True)

        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                scores = self.evaluate_now()
                if self.after_eval is not None and self.after_eval(self.num_timesteps, scores) is False:
                    self.stopped = True
                    return False
            return True

        def evaluate_now(self) -> dict[str, Any]:
            """One evaluation of the current model: recorded, saved and logged."""
            scores = self.evaluator.evaluate(
                self.model, self.n_eval_episodes, self.deterministic, self.seed, progress=self.verbose >= 2
            )
            self.last_scores = scores
            self.evaluations_timesteps.append(self.num_timesteps)
            self.evaluations_results.append(scores["episode_returns"])
            self.evaluations_length.append(scores["episode_lengths"])
            self.evaluations_successes.append(scores["episode_successes"])
            if self.log_path is not None:
                np.savez(
                    self.log_path,
                    timesteps=self.evaluations_timesteps,
                    results=self.evaluations_results,
                    ep_lengths=self.evaluations_length,
                    successes=self.evaluations_successes,
                )
            mean_reward, std_reward = scores["mean_return"], scores["std_return"]
            mean_length, std_length = float(np.mean(scores["episode_lengths"])), float(np.std(scores["episode_lengths"]))
            self.last_mean_reward = mean_reward
            if self.verbose >= 1:
                print(f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean_reward:.2f} +/- {std_reward:.2f}")
                print(f"Episode length: {mean_length:.2f} +/- {std_length:.2f}")
                print(f"Success rate: {100 * scores['success_rate']:.2f}%")
            self.logger.record("eval/mean_reward", float(mean_reward))
            self.logger.record("eval/mean_ep_length", mean_length)
            self.logger.record("eval/success_rate", scores["success_rate"])
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.dump(self.num_timesteps)
            if mean_reward > self.best_mean_reward:
                self.best_mean_reward = mean_reward
                if self.best_model_save_path is not None:
                    if self.verbose >= 1:
                        print("New best mean reward!")
                    self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            return scores

        def _on_training_end(self) -> None:
            if self.owns_evaluator:
                self.evaluator.close()

    BatchedEvalCallback.__qualname__ = "BatchedEvalCallback"
    return BatchedEvalCallback


def __getattr__(name: str) -> Any:
    if name == "BatchedEvalCallback":  # defined on first use: it subclasses SB3's BaseCallback (imports torch)
        cls = _make_callback_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
