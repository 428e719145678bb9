"""Scripted and policy collection in worker processes, with the bytes of the sequential loop.

The episodes of a source are not seeded one by one: the env is seeded once and each reset continues its RNG, and
the policy's own draws (the scripted mixture's, a random policy's, SB3's) continue from one episode to the next.
Worker ``k`` of ``n`` plays the ``k``-th contiguous block of the episodes; to start where the sequential loop
would be, it builds the env and the source as ``collect_dataset`` does, then for every earlier episode resets the
env and draws what that episode drew on the policy's side (``EpisodePlan.skip``; an episode lasts the env's time
limit, the draws do not depend on the observations). Whether that reached the loop's state is checked, not
assumed: every worker reports the random states (the policy's and the env's) where its block starts and where it
ends, and the blocks are kept only if each one starts where the one before it ended. Otherwise (an episode ended
before the time limit, an env that draws while it steps) the episodes are collected again in one process.
"""

from __future__ import annotations

import hashlib
import itertools
import multiprocessing as mp
import pickle
import queue
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.data.collect.rollouts import _episode_steps, _PhysicsStateRecorder, open_env, rollout
from sb3_pref.data.collect.sources import EpisodePlan, episode_plan
from sb3_pref.utils import StageEstimate


@dataclass(frozen=True)
class Recipe:
    """What a worker needs to build the env and the source exactly as ``collect_dataset`` built them."""

    env_name: str
    source: str
    n_episodes: int
    seed: int
    env_kwargs: dict[str, Any]
    kw: dict[str, Any]
    policy: Any
    deterministic: bool
    torch_threads: int | None


def random_state(plan: EpisodePlan, env: gym.Env) -> str | None:
    """A digest of the policy side's random state and of the env's RNGs (None if the policy's is unknown)."""
    policy = plan.rng_state()
    if policy is None:
        return None
    base = env.unwrapped
    owners = [base, getattr(getattr(base, "_env", None), "task", None)]  # a DMControl task holds its own
    states = [policy]
    for owner in owners:
        for name, value in sorted(vars(owner).items()) if owner is not None else ():
            if isinstance(value, np.random.Generator):
                states.append((name, value.bit_generator.state))
            elif isinstance(value, np.random.RandomState):
                states.append((name, value.get_state()))
    return hashlib.sha256(pickle.dumps(states)).hexdigest()


_done: Any = None  # in a worker: the queue it reports each finished episode to


def _init_worker(done: Any) -> None:
    global _done
    _done = done


def _play_block(recipe: Recipe, first: int, last: int) -> tuple[list[dict[str, np.ndarray]], dict[str, Any], str, str]:
    """Episodes ``first`` to ``last - 1``: (episodes, physics metadata, random state at the start, at the end)."""
    if recipe.torch_threads is not None:
        import torch

        torch.set_num_threads(recipe.torch_threads)
    env, _, recorder = open_env(recipe.env_name, recipe.seed, recipe.env_kwargs)
    try:
        plan = episode_plan(recipe.source, recipe.env_name, env, recipe.n_episodes, None, recipe.seed, dict(recipe.kw),
                     recipe.policy, recipe.deterministic)  # fmt: skip
        length = _episode_steps(env)
        for i in range(first):
            plan.skip(i, length)
            env.reset()
        start = random_state(plan, env)
        offset = plan.begin_episode
        begin = None if offset is None else (lambda i: offset(first + i))
        episodes = rollout(env, plan.policy, n_episodes=last - first, begin_episode=begin,
                           on_episode=lambda: _done.put(1))  # fmt: skip
        end = random_state(plan, env)
        meta = _PhysicsStateRecorder.attach_to(recorder, episodes)
    finally:
        env.close()
    return episodes, meta, start, end  # type: ignore[return-value]


def collect_in_workers(
    recipe: Recipe, n_jobs: int, bar: Any, estimate: StageEstimate | None = None
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]] | None:
    """The episodes (and physics metadata) of ``recipe`` played by ``n_jobs`` spawned workers, or None if the
    blocks do not join up (see the module's docstring). ``bar`` and ``estimate`` move with each finished episode."""
    bounds = np.linspace(0, recipe.n_episodes, n_jobs + 1).round().astype(int)
    blocks = [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if b > a]
    ctx = mp.get_context("spawn")
    done = ctx.Queue()
    try:
        with ProcessPoolExecutor(len(blocks), mp_context=ctx, initializer=_init_worker, initargs=(done,)) as pool:
            futures = [pool.submit(_play_block, recipe, a, b) for a, b in blocks]
            while not all(f.done() for f in futures):
                try:
                    done.get(timeout=0.2)
                except queue.Empty:
                    continue
                bar.update(1)
                if estimate is not None:
                    estimate.tick()
            parts = [f.result() for f in futures]
    except BrokenProcessPool:
        warnings.warn("a collection worker died (with the 'spawn' start method a script must guard its code with "
                      "`if __name__ == '__main__':`): collecting in one process", stacklevel=3)  # fmt: skip
        return None
    if any(part[3] is None for part in parts) or any(
        before[3] != after[2] for before, after in itertools.pairwise(parts)
    ):
        warnings.warn("the workers' episode blocks do not join up (an episode ended before the time limit, or the env "
                      "draws random numbers while it steps): collecting in one process", stacklevel=3)  # fmt: skip
        return None
    return [ep for part in parts for ep in part[0]], parts[0][1]


def torch_threads() -> int | None:
    """The torch thread count of this process (a policy's actions depend on it), None if torch is not imported."""
    torch = sys.modules.get("torch")
    return None if torch is None else torch.get_num_threads()
