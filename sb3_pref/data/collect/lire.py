"""LiRE's dataset protocol (Choi et al. 2024, the paper's datasets): SAC trained online on the ground-truth
reward, and per task the first ``q`` x 100k transitions of each SAC run, ``q`` chosen per task so that the buffer
holds a medium share of successful episodes (LiRE's Table 1 / appendix; /work/shared/notes/reference-facts.md).

LiRE concatenates 3 SAC runs per task; ``lire_buffer(runs=1)`` is the allowed cut (one run), stated in every card.
The collection is resumable (checkpoint.py): a killed one continues bit for bit from its last checkpoint.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.collect import collect_dataset
from sb3_pref.data.collect.cache import card_path, dataset_card, load_existing, write_card
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import canonical_name
from sb3_pref.utils import DataError, data_root

# q per task, in units of LIRE_UNIT transitions (LiRE's released buffers)
LIRE_Q = {
    "box-close": 8, "button-press-topdown": 1, "button-press-topdown-wall": 1.5, "dial-turn": 3,
    "drawer-open": 1, "lever-pull": 3, "sweep-into": 1, "sweep": 7,
}  # fmt: skip
LIRE_UNIT = 100_000
LIRE_RUNS = 3  # LiRE's SAC runs per task
DEFAULT_CHECKPOINT_EVERY = 10_000  # a multiple of MetaWorld's 500-step episodes
RETURN_BINS = 10


def lire_steps(task: str) -> int:
    """The transitions LiRE keeps of each SAC run on ``task``: q x 100k."""
    name = canonical_name(task)
    if name not in LIRE_Q:
        raise DataError(f"LiRE's protocol has no q for {task!r}; its tasks: {', '.join(LIRE_Q)}", field="env")
    return round(LIRE_Q[name] * LIRE_UNIT)


def lire_card(dataset: OfflineDataset, task: str, runs: int) -> dict[str, Any]:
    """The protocol's figures of a buffer: steps, success fraction, a return histogram and the fingerprint."""
    returns = dataset.episode_returns
    counts, edges = np.histogram(returns, bins=RETURN_BINS)
    return {
        "protocol": "lire", "q": LIRE_Q[canonical_name(task)], "steps_per_run": lire_steps(task), "runs": runs,
        "runs_lire": LIRE_RUNS, "cut": None if runs >= LIRE_RUNS else f"{runs} SAC run(s) instead of LiRE's {LIRE_RUNS}",
        "transitions": len(dataset), "episodes": dataset.n_episodes,
        "success_fraction": float(dataset.episode_successes.mean()),
        "return_histogram": {"counts": counts.tolist(), "edges": [float(e) for e in edges]},
        # where this buffer's SAC reaches LiRE's "about 50 % success" (the last 10 episodes): the other cut the
        # protocol allows when our SAC learns faster or slower than PEBBLE's (one run only)
        "success_50_step": success_step(dataset) if runs == 1 else None,
        "fingerprint": dataset.fingerprint(),
    }  # fmt: skip


def success_step(dataset: OfflineDataset, target: float = 0.5, window: int = 10) -> int | None:
    """The transitions up to the end of the first episode at which the last ``window`` episodes succeed at
    ``target`` or more (None: never within the buffer)."""
    success = dataset.episode_successes.astype(np.float64)
    if success.size < window:
        return None
    rate = np.convolve(success, np.ones(window) / window, mode="valid")  # rate[j]: episodes j .. j + window - 1
    hits = np.flatnonzero(rate >= target - 1e-12)
    if hits.size == 0:
        return None
    return int(np.cumsum(dataset.episode_lengths)[hits[0] + window - 1])


def lire_buffer(
    task: str,
    seed: int = 0,
    runs: int = 1,
    out: str | os.PathLike | None = None,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    checkpoint_dir: str | os.PathLike | None = None,
    force: bool = False,
    progress: bool = True,
    verbose: bool = True,
    **kw: Any,
) -> OfflineDataset:
    """The LiRE-style buffer of ``task``: ``runs`` SAC runs (seeds ``seed``, ``seed + 1``, ...) of q x 100k
    transitions each, resumable; its card gets the ``lire`` block of ``lire_card``. ``kw`` goes to
    ``collect_dataset`` (e.g. ``sac_kwargs``)."""
    steps = lire_steps(task)
    target = lire_path(task, seed, runs) if out is None else Path(out)
    if target.suffix != ".npz":
        target = target.with_name(target.name + ".npz")
    if target.exists() and not force:
        return load_existing(target, "LiRE-style buffer", verbose)
    dataset = collect_dataset(task, "sac", n_steps=steps, seed=seed, out=target, force=force, progress=progress,
                              verbose=verbose, runs=runs, checkpoint_every=checkpoint_every,
                              checkpoint_dir=checkpoint_dir, **kw)  # fmt: skip
    old = json.loads(card_path(target).read_text()) if card_path(target).is_file() else {}
    write_card(dataset, target, **{k: v for k, v in old.items() if k not in dataset_card(dataset)},
               lire=lire_card(dataset, task, runs))  # fmt: skip
    return dataset


def lire_path(task: str, seed: int, runs: int) -> Path:
    """A LiRE-style buffer's place in the cache: ``<data_root>/datasets/<task>/lire-q<q>-r<runs>-s<seed>.npz``."""
    name = canonical_name(task)
    return data_root() / "datasets" / name / f"lire-q{LIRE_Q[name]:g}-r{runs}-s{seed}.npz"
