"""D4RL-style dicts and HDF5 / ``.pkl`` / ``.npz`` files (``OfflineDataset.from_d4rl``)."""

from __future__ import annotations

import os
from collections.abc import Mapping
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
    _next_from_rows,
)
from sb3_pref.utils import DataError, read_pickle


# ---------------------------------------------------------------------- D4RL
_SUCCESS_KEYS = ("successes", "success", "infos/success", "is_success")

def _read_hdf5(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise DataError("file not found", path)
    try:
        import h5py
    except ImportError as exc:
        raise DataError("reading HDF5 needs h5py: pip install 'sb3-pref[hdf5]'", path) from exc
    wanted = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", *_SUCCESS_KEYS)
    out: dict[str, np.ndarray] = {}
    try:
        with h5py.File(path, "r") as f:
            for key in wanted:
                if key in f and isinstance(f[key], h5py.Dataset):
                    out[key] = f[key][()]
            if not out:
                raise DataError(f"holds none of the D4RL keys; found {sorted(f.keys())}", path, "observations")
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"not a readable HDF5 file ({type(exc).__name__}: {exc})", path) from exc
    return out

def read_d4rl(
    source: str | os.PathLike | Mapping[str, Any], trust_pickle: bool = False, **metadata: Any
) -> DatasetArrays:
    """A D4RL-style dict (``env.get_dataset()``) or HDF5 file with ``observations``, ``actions``, ``rewards``,
    ``terminals`` and ``timeouts`` (``next_observations`` and ``successes`` optional).

    Episodes end at ``terminals`` or ``timeouts``; rows after the last end form a final episode.
    ``timeouts`` may be missing (old D4RL files): then only terminals end episodes. Without
    ``next_observations`` the next row of the same episode is used, and an episode's last step gets
    its own observation (documented in docs/formats.md).
    """
    if isinstance(source, Mapping):
        data, path = source, None
    else:
        path = Path(source)
        if path.suffix in (".pkl", ".pickle"):
            data = read_pickle(path, trust=trust_pickle)
            if not isinstance(data, Mapping):
                raise DataError(f"expected a pickled dict of arrays, got {type(data).__name__}", path)
        elif path.suffix == ".npz":
            if not path.exists():
                raise DataError("file not found", path)
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        else:
            data = _read_hdf5(path)
    obs = _vector(data, "observations", path)
    n = obs.shape[0]
    if n == 0:
        raise DataError("holds no transitions", path, "observations")
    actions = _vector(data, "actions", path, n)
    rewards = _field(data, "rewards", path, ndim=1, length=n).astype(np.float32)  # type: ignore[union-attr]
    terminals = _flags(data, "terminals", path, n)
    assert terminals is not None
    timeouts = _flags(data, "timeouts", path, n, required=False)
    timeouts = np.zeros(n, dtype=bool) if timeouts is None else timeouts
    successes = None
    for key in _SUCCESS_KEYS:
        if key in data:
            successes = _flags(data, key, path, n)
            break
    starts = _starts_from_ends(terminals | timeouts)
    if "next_observations" in data:
        next_obs = _vector(data, "next_observations", path, n)
        if next_obs.shape[1] != obs.shape[1]:
            raise DataError(
                f"width {next_obs.shape[1]} differs from observations width {obs.shape[1]}", path, "next_observations"
            )
    else:
        next_obs = _next_from_rows(obs, starts)
    meta = _metadata("d4rl", path, metadata)
    meta["derived_next_observations"] = "next_observations" not in data
    return _assemble(obs, actions, rewards, next_obs, terminals, timeouts & ~terminals, successes, starts, meta, path)
