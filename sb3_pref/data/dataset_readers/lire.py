"""LiRE replay-buffer pickles (``OfflineDataset.from_lire``)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset_readers._common import (
    DatasetArrays,
    _field,
    _flags,
    _vector,
    _starts_from_ends,
    _assemble,
    _metadata,
)
from sb3_pref.utils import DataError, read_pickle


# ---------------------------------------------------------------------- LiRE
_LIRE_KEYS = ("observations", "next_observations", "actions", "rewards", "dones", "success")

def read_lire(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    episode_length: int | None = None,
    dones_are_timeouts: bool = True,
    max_transitions: int | None = None,
    trust_pickle: bool = False,
    **metadata: Any,
) -> DatasetArrays:
    """A LiRE replay-buffer pickle (read with ``sb3_pref.utils.read_pickle``: numpy arrays and builtin containers
    only, unless ``trust_pickle``): a dict of ``observations``, ``next_observations``, ``actions``, ``rewards``,
    ``dones`` and (optional) ``success``.

    Episodes: with ``episode_length`` (500 for MetaWorld, 1000 for DMControl) rows are cut by position
    and the row count must be a multiple of it; without it, an episode ends after every ``done``; with
    neither (no ``dones`` set and no ``episode_length``) it raises. LiRE's MetaWorld/DMControl ``dones``
    are time-limit ends, so by default they are stored as ``timeouts`` and ``terminals`` stay False
    (MetaWorld never terminates); ``dones_are_timeouts=False`` stores them as ``terminals``.

    Several paths (LiRE's three SAC seeds) are read one after another; ``max_transitions`` keeps only the
    first rows of each file (LiRE's ``q x 100k``). Extra keyword arguments (``env_name=``,
    ``suite="metaworld"|"dmc"``) go into ``metadata``.
    """
    paths = [Path(path)] if isinstance(path, (str, os.PathLike)) else [Path(p) for p in path]
    if not paths:
        raise DataError("no LiRE file given", field="path")
    if max_transitions is not None and int(max_transitions) <= 0:
        raise DataError(f"must be positive, got {max_transitions}", paths[0], "max_transitions")
    parts = [_lire_file(p, episode_length, dones_are_timeouts, max_transitions, trust_pickle) for p in paths]
    for key in ("observations", "actions"):
        widths = [part[key].shape[1] for part in parts]
        if len(set(widths)) > 1:
            odd = next(i for i, w in enumerate(widths) if w != widths[0])
            raise DataError(f"width {widths[odd]} differs from {widths[0]} in {paths[0]}", paths[odd], key)
    cat = {k: np.concatenate([part[k] for part in parts]) for k in parts[0] if k not in ("starts", "successes")}
    offsets = np.cumsum([0] + [len(part["rewards"]) for part in parts])
    starts = np.concatenate([part["starts"][:-1] + off for part, off in zip(parts, offsets, strict=False)] + [offsets[-1:]])
    has_success = [part["successes"] is not None for part in parts]
    if any(has_success) and not all(has_success):
        missing = paths[has_success.index(False)]
        raise DataError("missing while other files have it", missing, "success")
    successes = np.concatenate([part["successes"] for part in parts]) if all(has_success) else None
    meta = _metadata("lire", paths[0] if len(paths) == 1 else None, metadata)
    if len(paths) > 1:
        meta["source_path"] = [os.fspath(p) for p in paths]
    meta["episode_rule"] = "position" if episode_length is not None else "dones"
    if max_transitions is not None:
        meta["max_transitions"] = int(max_transitions)
    return _assemble(
        cat["observations"],
        cat["actions"],
        cat["rewards"],
        cat["next_observations"],
        cat["terminals"],
        cat["timeouts"],
        successes,
        starts.astype(np.int64),
        meta,
        paths[0] if len(paths) == 1 else None,
    )

def _lire_file(
    path: Path, episode_length: int | None, dones_are_timeouts: bool, max_transitions: int | None, trust_pickle: bool
) -> dict[str, Any]:
    """One LiRE pickle, checked, with its episode offsets."""
    data = read_pickle(path, trust=trust_pickle)
    if not isinstance(data, Mapping):
        raise DataError(f"expected a pickled dict of arrays, got {type(data).__name__}", path)
    if max_transitions is not None:
        data = {k: (np.asarray(v)[: int(max_transitions)] if k in _LIRE_KEYS else v) for k, v in data.items()}
    obs = _vector(data, "observations", path)
    n = obs.shape[0]
    if n == 0:
        raise DataError("holds no transitions", path, "observations")
    actions = _vector(data, "actions", path, n)
    rewards = _field(data, "rewards", path, ndim=1, length=n).astype(np.float32)  # type: ignore[union-attr]
    next_obs = _vector(data, "next_observations", path, n)
    if next_obs.shape[1] != obs.shape[1]:
        raise DataError(f"width {next_obs.shape[1]} differs from observations width {obs.shape[1]}", path, "next_observations")
    dones = _flags(data, "dones", path, n)
    assert dones is not None
    successes = _flags(data, "success", path, n, required=False)

    if episode_length is not None:
        if int(episode_length) <= 0:
            raise DataError(f"must be positive, got {episode_length}", path, "episode_length")
        episode_length = int(episode_length)
        if n % episode_length:
            raise DataError(
                f"{n} rows is not a whole number of {episode_length}-step episodes (pass the right episode_length)",
                path,
                "episode_length",
            )
        starts = np.arange(0, n + 1, episode_length, dtype=np.int64)
        inside = dones.copy()
        inside[starts[1:] - 1] = False
        if np.any(inside):
            i = int(np.argmax(inside))
            raise DataError(f"row {i} is done but lies inside a {episode_length}-step episode", path, "dones")
    elif np.any(dones):
        starts = _starts_from_ends(dones)
    else:
        raise DataError(
            "no row is done, so episodes cannot be found; pass episode_length= (500 for MetaWorld, 1000 for DMControl)",
            path,
            "dones",
        )
    zeros = np.zeros(n, dtype=bool)
    terminals, timeouts = (zeros, dones) if dones_are_timeouts else (dones, zeros)
    return {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "next_observations": next_obs,
        "terminals": terminals,
        "timeouts": timeouts,
        "successes": successes,
        "starts": starts,
    }
