"""The batched evaluator: episodes side by side, in this process or in worker processes (``workers``); ``evaluate``."""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
import traceback
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.envs.make import env_suite
from sb3_pref.evaluation.workers import (
    START_METHODS,
    WORKER_MODES,
    Command,
    EnvSource,
    Result,
    _check_count,
    _is_vec_env,
    _load_model,
    _model_payload,
    _NoBar,
    _progress_bar,
    _run_commands,
    _Worker,
    env_recipe,
    episode_seeds,
)
from sb3_pref.utils import available_cores


# ---------------------------------------------------------------------------------------------- the evaluator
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
        self._in_flight: PendingEvaluation | None = None  # submitted, not yet collected
        self.seconds_per_episode: float | None = None  # of the last evaluation (in the workers: until it was seen done)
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
            self._workers += [_Worker(ctx, self._payload, i, _worker_main) for i in range(len(self._workers), n)]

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
        if self._in_flight is not None:
            raise RuntimeError("an evaluation is in flight in this Evaluator; collect its result() first")
        n_episodes = int(n_episodes)
        seeds = None
        if self.n_envs > 1 and self.worker_mode == "episodes":
            pending = self.submit(model, n_episodes, deterministic, seed)
            if pending is not None:
                out = pending.result(progress=progress, rebuild=False)
                if out is not None:
                    return out
                seeds = pending.seeds
            warnings.warn(
                f"{type(model).__name__} cannot be copied to the evaluation workers exactly (see "
                "sb3_pref.evaluation._model_payload): they step the envs in lockstep and this process predicts",
                stacklevel=2,
            )
        if seeds is None:
            seeds = episode_seeds(n_episodes, seed)
        return self._evaluate_here(model, n_episodes, deterministic, seeds, progress)

    def _evaluate_here(
        self, model: Any, n_episodes: int, deterministic: bool, seeds: list[int], progress: bool
    ) -> dict[str, Any]:
        """This process predicts every action; the envs step here (``n_envs=1``) or in the workers in lockstep."""
        n_slots = self.n_slots(n_episodes)
        self._ensure_slots(n_slots)
        torch = sys.modules.get("torch")
        threads = None if torch is None or self.torch_threads is None else torch.get_num_threads()
        if threads is not None and threads != self.torch_threads:
            torch.set_num_threads(self.torch_threads)  # type: ignore[union-attr]
        try:
            bar = _progress_bar(n_episodes, progress)
            start = time.perf_counter()
            try:
                out = self._evaluate(model, n_episodes, deterministic, seeds, n_slots, bar)
            finally:
                bar.close()
            self.seconds_per_episode = (time.perf_counter() - start) / n_episodes
            return out
        finally:
            if threads is not None and threads != self.torch_threads:
                torch.set_num_threads(threads)  # type: ignore[union-attr]

    def submit(
        self, model: Any, n_episodes: int = 10, deterministic: bool = True, seed: int | None = None
    ) -> PendingEvaluation | None:
        """Start an evaluation of a snapshot of ``model`` (its weights as they are now) in the worker processes and
        return at once; ``PendingEvaluation.result()`` gives what ``evaluate`` would have returned for that
        snapshot. None (nothing started) where the workers cannot play the episodes on their own: ``n_envs=1``,
        ``worker_mode="steps"``, or a model ``_model_payload`` cannot copy exactly; then call ``evaluate``.
        One evaluation at a time: collect the result before the next call."""
        _check_count("n_episodes", n_episodes)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        if self._closed:
            raise RuntimeError("this Evaluator is closed")
        if self._in_flight is not None:
            raise RuntimeError("an evaluation is in flight in this Evaluator; collect its result() first")
        if self.n_envs == 1 or self.worker_mode != "episodes":
            return None
        payload = _model_payload(model)
        if payload is None:
            return None
        seeds = episode_seeds(int(n_episodes), seed)
        n_slots = self.n_slots(len(seeds))
        n_workers = min(self.n_envs, n_slots)  # max_parallel caps the episodes at a time over all workers
        self._start_workers(n_workers)
        blocks = [b.tolist() for b in np.array_split(np.arange(len(seeds)), n_workers)]
        slots = [len(b) for b in np.array_split(np.arange(n_slots), n_workers)]  # n_slots in all, never more
        for worker, block, n in zip(self._workers, blocks, slots, strict=False):
            worker.send("episodes", (payload, [seeds[i] for i in block], deterministic, min(n, len(block))))
        self._in_flight = PendingEvaluation(self, payload, deterministic, seeds, blocks)
        return self._in_flight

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
        self._in_flight = None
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


class PendingEvaluation:
    """An evaluation ``Evaluator.submit`` started in the workers: ``ready()`` says whether every worker has
    answered, ``result()`` waits for them and returns what ``Evaluator.evaluate`` returns for the snapshot."""

    def __init__(
        self, evaluator: Evaluator, payload: tuple[str, bytes], deterministic: bool, seeds: list[int],
        blocks: list[list[int]],
    ) -> None:  # fmt: skip
        self.evaluator = evaluator
        self.payload = payload
        self.deterministic = deterministic
        self.seeds = seeds
        self.blocks = blocks  # worker w plays the episodes blocks[w]
        self._done = False
        self._result: dict[str, Any] | None = None
        self._start = time.perf_counter()
        self._seen_ready: float | None = None

    def ready(self) -> bool:
        if self._done or self._seen_ready is not None:
            return True
        if all(w.ready() for w, _ in zip(self.evaluator._workers, self.blocks, strict=False)):
            self._seen_ready = time.perf_counter()
        return self._seen_ready is not None

    def result(self, progress: bool = False, rebuild: bool = True) -> dict[str, Any] | None:
        """The scores (waiting for the workers if need be). If a worker could not rebuild the model from its
        bytes, this process rebuilds it and steps the workers' envs in lockstep (``rebuild=False``: None instead,
        for a caller that still holds the model as it was)."""
        if not self._done:
            bar = _progress_bar(len(self.seeds), progress)
            try:
                self._result = self._collect(bar)
            finally:
                bar.close()
                self._done = True
                self.evaluator._in_flight = None
            end = self._seen_ready if self._seen_ready is not None else time.perf_counter()
            self.evaluator.seconds_per_episode = (end - self._start) / len(self.seeds)
            if self._result is None and rebuild:
                warnings.warn("an evaluation worker could not rebuild the model: this process predicts, the "
                              "workers step the envs in lockstep", stacklevel=2)  # fmt: skip
                model = _load_model(*self.payload)
                self._result = self.evaluator._evaluate_here(
                    model, len(self.seeds), self.deterministic, self.seeds, progress
                )
        return self._result

    def _collect(self, bar: Any) -> dict[str, Any] | None:
        """Every worker's answer (all are read, so that all stay in step); None if one could not rebuild the model."""
        parts: list[dict[str, Any] | None] = []
        n_success = n_done = 0
        for worker, block in zip(self.evaluator._workers, self.blocks, strict=False):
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
        return _summary(merged["episode_returns"], merged["episode_lengths"], merged["episode_successes"], self.seeds, gt)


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
        if env_suite(env_name) == "gym":
            return 1
    return 1 if available_cores() < 2 else 2

