"""What every reader shares: ``DatasetArrays`` (the arrays of an ``OfflineDataset``) and the checks and
assembly of fields, flags and episode boundaries."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from sb3_pref.utils import DataError, check_array


class DatasetArrays(NamedTuple):
    """What a reader returns: the fields of an ``OfflineDataset`` (``observations`` ... ``episode_starts``, in the
    stored layout), its ``metadata``, and the ``path`` that validation errors name."""

    arrays: dict[str, np.ndarray]
    metadata: dict[str, Any]
    path: str | os.PathLike | None

# ---------------------------------------------------------------------- helpers
def _field(
    data: Mapping[str, Any],
    key: str,
    path: str | os.PathLike | None,
    *,
    ndim: int | tuple[int, ...],
    length: int | None = None,
    required: bool = True,
) -> np.ndarray | None:
    """``data[key]`` as a numeric array of rank ``ndim`` (a trailing axis of size 1 is squeezed for 1-d fields)."""
    if key not in data:
        if required:
            raise DataError(f"missing; found keys {sorted(map(str, data.keys()))}", path, key)
        return None
    arr = check_array(data[key], key, path=path)
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise DataError(f"must be numeric, got dtype {arr.dtype}", path, key)
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if 1 in ndims and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim not in ndims:
        raise DataError(f"expected a {' or '.join(map(str, ndims))}-d array, got shape {arr.shape}", path, key)
    if length is not None and arr.shape[0] != length:
        raise DataError(f"expected {length} rows (as in 'observations'), got {arr.shape[0]}", path, key)
    return arr

def _flags(
    data: Mapping[str, Any], key: str, path: str | os.PathLike | None, n: int, required: bool = True
) -> np.ndarray | None:
    """A 0/1 (or boolean) flag column."""
    arr = _field(data, key, path, ndim=1, length=n, required=required)
    if arr is None:
        return None
    if arr.dtype != bool:
        bad = ~np.isin(arr, (0, 1))
        if np.any(bad):
            i = int(np.argmax(bad))
            raise DataError(f"must hold only 0/1 or booleans; row {i} holds {arr[i].item()!r}", path, key)
    return arr.astype(bool)

def _vector(data: Mapping[str, Any], key: str, path: str | os.PathLike | None, n: int | None = None) -> np.ndarray:
    """A (N, dim) float column; a 1-d column is read as (N, 1)."""
    arr = _field(data, key, path, ndim=(1, 2), length=n)
    assert arr is not None
    return (arr[:, None] if arr.ndim == 1 else arr).astype(np.float32)

def _starts_from_ends(ends: np.ndarray) -> np.ndarray:
    """Episode offsets from a per-row 'episode ends here' flag (the rows after the last end form a final episode)."""
    n = ends.shape[0]
    cut = np.flatnonzero(ends[:-1]) + 1
    return np.concatenate([[0], cut, [n]]).astype(np.int64)

def _assemble(
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray,
    successes: np.ndarray | None,
    starts: np.ndarray,
    metadata: dict[str, Any],
    path: str | os.PathLike | None,
) -> DatasetArrays:
    """Mark every non-terminal episode end as a timeout and check that flags lie only at episode ends."""
    timeouts = timeouts.copy()
    last = starts[1:] - 1
    timeouts[last] |= ~terminals[last]
    # A flag inside an episode would mean the split rule and the flags disagree.
    inside = (terminals | timeouts).copy()
    inside[last] = False
    if np.any(inside):
        i = int(np.argmax(inside))
        field = "terminals" if terminals[i] else "timeouts"
        raise DataError(f"row {i} ends an episode but is not at an episode boundary", path, field)
    arrays = {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "next_observations": next_obs,
        "terminals": terminals,
        "timeouts": timeouts,
        "successes": np.zeros(obs.shape[0], dtype=bool) if successes is None else successes,
        "episode_starts": starts,
    }
    return DatasetArrays(arrays, metadata, path)

def _metadata(fmt: str, path: str | os.PathLike | None, extra: dict[str, Any]) -> dict[str, Any]:
    meta: dict[str, Any] = {"source": fmt, "source_path": None if path is None else os.fspath(path)}
    meta.update(extra)
    return meta

def _next_from_rows(obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """next_obs[i] = obs[i + 1] within an episode; an episode's last step gets its own observation."""
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    last = starts[1:] - 1
    nxt[last] = obs[last]
    return nxt
