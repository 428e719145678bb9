"""``collect_dataset``: make an offline dataset by rolling out scripted experts, SAC or a given policy.

Sources:

- ``scripted`` (default for MetaWorld): MetaWorld's scripted experts mixed with novice behaviour, with a quality
  that rises over the dataset like a learning agent's replay buffer (see ``ScriptedMixture``, docs/datasets.md).
- ``sac`` (default elsewhere): SB3 SAC trained online on the ground-truth reward; the dataset is its replay buffer.
- ``policy``: roll out an SB3 model zip, an already loaded model, or ``"random"``.

The package: ``rollouts`` (episodes of a policy, the recorders), ``sources`` (scripted, sac, policy) and
``cache`` (the cached files and their cards). Datasets are cached under
``<data_root>/datasets/<env>/<source>-e<episodes>-s<seed>.npz`` with a dataset card (``.card.json``) next to them.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref._version import __version__
from sb3_pref.data.collect.cache import (
    card_path,
    dataset_card,
    dataset_path,
    format_card,
    load_existing,
    write_card,
)
from sb3_pref.data.collect import checkpoint
from sb3_pref.data.collect.parallel import Recipe, collect_in_workers, torch_threads
from sb3_pref.data.collect.rollouts import (
    PROGRESS_INTERVAL_S,
    Policy,
    _episode_steps,
    _PhysicsStateRecorder,
    _progress_bar,
    open_env,
    rollout,
)
from sb3_pref.data.collect.sources import (
    DEFAULT_EPISODES,
    DEFAULT_SAC_STEPS,
    SCRIPTED_POWER,
    SOURCE_KEYWORDS,
    SOURCES,
    ScriptedMixture,
    _collect_sac,
    _policy_cache_key,
    episode_plan,
    quality_schedule,
)
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import canonical_name, env_suite
from sb3_pref.utils import DataError, StageEstimate, available_cores, check_folder_target

__all__ = [
    "DEFAULT_EPISODES",
    "DEFAULT_SAC_STEPS",
    "PROGRESS_INTERVAL_S",
    "SCRIPTED_POWER",
    "SOURCES",
    "SOURCE_KEYWORDS",
    "STEPS_PER_JOB",
    "Policy",
    "ScriptedMixture",
    "card_path",
    "collect_dataset",
    "dataset_card",
    "dataset_path",
    "format_card",
    "quality_schedule",
    "rollout",
    "write_card",
]  # fmt: skip


#: the default and ``-1`` start a worker per this many env steps at most (50 MetaWorld episodes): a worker's start
#: (spawn and imports, 3.4 s alone; a MetaWorld env's ~1.4 s build) costs more than fewer steps save
#: (docs/zoo.md#dataset-collection-in-workers)
STEPS_PER_JOB = 25_000


# ---------------------------------------------------------------------------------------------- entry point
def _n_jobs(n_jobs: Any, n_episodes: int | None, episode_steps: int = 500) -> int:
    # None: this process's share of the cores (its torch threads, so a grid that runs 2 jobs of 1 thread each keeps
    # one process per job); -1: every core. Both start one worker per STEPS_PER_JOB steps at most. Measured on a free
    # 2-core AVX2 EPYC, 300 box-close episodes took 105 s in one process and 64 s in 2 workers (docs/zoo.md).
    if n_jobs is None or (n_jobs == -1 and not isinstance(n_jobs, bool)):
        cores = available_cores()
        if n_jobs is None:
            cores = min(cores, torch_threads() or cores)
        return max(1, min(cores, (n_episodes or 0) * episode_steps // STEPS_PER_JOB))
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or n_jobs < 1:
        raise DataError(f"must be a positive integer, -1 (every core) or None (this process's torch threads), got {n_jobs!r}",
                        field="n_jobs")  # fmt: skip
    return int(n_jobs) if n_episodes is None else max(1, min(int(n_jobs), n_episodes))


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

def _check_resumable(kw: dict[str, Any], source: str) -> bool:
    """Whether the collection checkpoints (``checkpoint_every``), which only source ``sac`` can."""
    resumable = kw.get("checkpoint_every") is not None
    if resumable and source != "sac":
        raise DataError(f"only applies to source 'sac', not {source!r}", field="checkpoint_every")
    return resumable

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

def _save(dataset: OfflineDataset, path: Path, origin: float | None, verbose: bool, what: str = "") -> OfflineDataset:
    dataset.save(path, force=True)
    # The time goes into the card, not the .npz: the same seed gives the same bytes. ``origin``: the perf_counter
    # reading the collection's wall time counts from (a resumed one's is moved back by the time its checkpoint
    # recorded); None: a checkpoint that recorded no time, so the total is unknown.
    write_card(dataset, path, collect_seconds=None if origin is None else round(time.perf_counter() - origin, 1))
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
    n_jobs: int | None = None,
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
    :param n_jobs: ``scripted`` and ``policy`` (with ``n_episodes``; not a model object): play the episodes in this
        many worker processes, with the bytes of one process (``sb3_pref.data.collect.parallel``); None (the
        default): as many as this process has torch threads (at most the cores), -1: every core, both at most one
        worker per ``STEPS_PER_JOB`` env steps (50 MetaWorld episodes); 1: in this process. ``sac`` is one online
        run, in this process. Not part of the cache name: it does not change the dataset.
    :param kw: ``scripted``: ``bias, novice, chunk, noise_min, noise_max, correlation`` (``ScriptedMixture``) and
        ``jitter, power`` (``quality_schedule``); ``sac``: ``sac_kwargs`` (passed to ``SAC``), ``until_success``
        (stop once the last ``success_window`` episodes, default 10, succeed at this fraction; ``n_steps`` is then
        the cap: LiRE's "SAC replay buffer up to ~50 % success"; with ``success_min_steps``, not before that many steps)
        and ``keep_last`` (keep the newest whole episodes
        holding at most this many transitions, as a FIFO replay buffer of that size would) and ``runs`` (this many
        SAC runs, seeds ``seed``, ``seed + 1``, ..., each of ``n_steps`` and cached on its own, their buffers
        concatenated in seed order as LiRE's files hold 3 runs; ``force`` rewrites the output, not the cached runs)
        and ``torch_threads`` (SAC's torch threads, default 1: the buffer depends on the thread count, so a fixed
        count makes it the seed's on any machine; restored afterwards; None keeps the caller's) and ``sac_update``
        (``"fused"``, the default: ``sb3_pref.algos.sac.SAC``, SB3's SAC with its gradient step fused, about 1.6x
        faster per update on our shared CPU; ``"sb3"``: SB3's own ``train()``, the datasets, cache names and bytes of before).
    """
    suite = env_suite(env_name)
    env_name_c = canonical_name(env_name)
    if source is None:
        source = "scripted" if suite == "metaworld" else "sac"
    if source not in SOURCES:
        raise DataError(f"unknown source {source!r}; expected one of {SOURCES}", field="source")
    _check_sizes(n_episodes, n_steps)
    if n_jobs is not None:
        _n_jobs(n_jobs, None)  # checked before any work
    if n_episodes is None and n_steps is None:
        if source == "sac":
            n_steps = DEFAULT_SAC_STEPS
        else:
            n_episodes = DEFAULT_EPISODES[source]
    runs = _check_runs(kw.pop("runs", 1), source)
    env_kwargs = dict(env_kwargs or {})
    policy_key = _policy_cache_key(policy) if source == "policy" else None
    resumable = _check_resumable(kw, source)
    extra = {
        k: v
        for k, v in {
            # checkpoints change where a run can stop, not what it collects: not part of the cache name
            **{k: v for k, v in kw.items() if k not in ("checkpoint_dir", "checkpoint_every")},
            "runs": runs if runs > 1 else None,
            "sac_update": kw.get("sac_update", "fused") if source == "sac" and kw.get("sac_update") != "sb3" else None,
            "env_kwargs": env_kwargs,
            "policy": None if policy_key == "random" else policy_key,
            "deterministic": deterministic if source == "policy" else None,
        }.items()
        if v
    }

    if out is not None:
        path = Path(out)
        if path.is_dir():  # never replaced, --force or not
            raise DataError("is a folder; out names the .npz file to write (e.g. out/data.npz)", path, "out")
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        if path.is_dir():
            raise DataError("is a folder, not a dataset file; it is never replaced", path, "out")
        check_folder_target(path.parent, "out")
        if path.exists() and not force:
            raise FileExistsError(f"{path} already exists; pass force=True (--force on the command line) to overwrite it")
    else:
        if source == "policy" and policy_key is None:
            raise DataError("a policy object cannot be cached; pass out=PATH", field="policy")
        path = dataset_path(env_name_c, source, n_episodes, n_steps, seed, extra)
        if path.exists() and not force:
            return load_existing(path, "cached dataset", verbose)

    if runs > 1:
        if resumable and kw.get("checkpoint_dir") is not None:  # one folder per run
            kw = {**kw, "checkpoint_dir": Path(kw["checkpoint_dir"])}
        return _concatenate_runs(env_name, path, runs, seed, n_episodes, n_steps, progress, env_kwargs, verbose, kw)
    origin: float | None = time.perf_counter()
    env, flattened, state_recorder = open_env(env_name, seed, env_kwargs)
    try:
        if source == "sac":
            steps = n_steps if n_steps is not None else n_episodes * _episode_steps(env)  # type: ignore[operator]
            if resumable:
                ckpt_dir = checkpoint_folder(path, kw.get("checkpoint_dir"), seed)
                kw = {**kw, "checkpoint_dir": ckpt_dir}
                before = checkpoint.seconds_before(ckpt_dir)
                origin = None if before is None else origin - before
            episodes, params = _collect_sac(env, steps, seed, progress, kw, origin, env_kwargs)
            physics_meta = _PhysicsStateRecorder.attach_to(state_recorder, episodes)
        else:
            recipe_kw = dict(kw)  # the plan takes its keywords out of kw
            plan = episode_plan(source, env_name_c, env, n_episodes, n_steps, seed, kw, policy, deterministic)
            params = plan.params
            jobs = _n_jobs(n_jobs, plan.n_episodes, _episode_steps(env))
            parallel = jobs > 1 and plan.n_episodes is not None and plan.rng_state() is not None
            if parallel and source == "policy" and policy_key is None:
                parallel = False  # a model object stays in this process
            collected = None
            size = f"{plan.n_episodes} episodes" if plan.n_episodes is not None else f"{plan.n_steps} steps"
            if parallel:
                recipe = Recipe(env_name, source, plan.n_episodes, seed, env_kwargs, recipe_kw,  # type: ignore[arg-type]
                                policy, deterministic, torch_threads())  # fmt: skip
                estimate = StageEstimate("collect", f"{plan.desc}, {size} in {jobs} workers", plan.n_episodes,
                                         "episodes", verbose, warmup=jobs)  # fmt: skip
                with _progress_bar(plan.n_episodes, f"{plan.desc} ({jobs} workers)", progress) as bar:
                    collected = collect_in_workers(recipe, jobs, bar, estimate)
            if collected is not None:
                episodes, physics_meta = collected
            else:
                total = plan.n_episodes or -(-plan.n_steps // _episode_steps(env))  # type: ignore[operator]
                estimate = StageEstimate("collect", f"{plan.desc}, {size}", total, "episodes", verbose)
                episodes = rollout(env, plan.policy, n_episodes=plan.n_episodes, n_steps=plan.n_steps,
                                   begin_episode=plan.begin_episode, progress=progress, desc=plan.desc,
                                   on_episode=estimate.tick)  # fmt: skip
                physics_meta = _PhysicsStateRecorder.attach_to(state_recorder, episodes)
        obs_keys = env.get_wrapper_attr("obs_keys") if env.has_wrapper_attr("obs_keys") else None
        episode_steps = _episode_steps(env)
    finally:
        env.close()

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
        "sb3_pref_version": __version__,
    }
    if flattened:
        metadata["obs_flattened"] = True
    metadata.update(physics_meta)  # {"physics_state": layout} where the states were recorded
    if obs_keys is not None:
        metadata["obs_order"] = env_kwargs.get("obs_order", "dm_control")
        metadata["obs_keys"] = [[k, n] for k, n in obs_keys]
    dataset = _save(OfflineDataset.from_episodes(episodes, metadata=metadata), path, origin, verbose)
    if resumable:  # the dataset is saved: its checkpoints are spent
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    return dataset


def checkpoint_folder(path: Path, given: str | os.PathLike | None, seed: int) -> Path:
    """Where a resumable SAC collection of ``path`` keeps its checkpoints: ``<path>.ckpt/`` beside the dataset, or
    ``<given>/seed_<seed>/``."""
    if given is not None:
        return Path(given) / f"seed_{seed}"
    return path.with_name(path.name[: -len(".npz")] + ".ckpt")
