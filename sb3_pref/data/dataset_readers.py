"""Readers for foreign offline-dataset formats: LiRE pickles, D4RL dicts/HDF5, Minari, SB3 replay buffers
(and ``write_minari``, the one writer: ``OfflineDataset.to_minari``).

Each ``read_*`` parses its input into the arrays of an ``OfflineDataset`` (``DatasetArrays``) and knows nothing
of the class: ``OfflineDataset.from_lire``, ``from_d4rl``, ``from_minari`` and ``from_replay_buffer`` call them
and build the dataset (``sb3_pref.data.importers`` has the same entry points as functions). The ``metadata``
records ``source`` (the format) and ``source_path`` (the file, or ``None`` for in-memory input), plus any extra
keyword arguments given (``env_name=``, ``suite=`` ...). Bad input raises one ``DataError`` naming the file and
the field.

Conventions shared by all readers (see docs/formats.md):

- ``terminals`` marks true environment ends (no bootstrapping); ``timeouts`` marks every other
  episode end (time limit, end of a buffer or of the file). So every episode's last step is either
  a terminal or a timeout, and ``OfflineDataset.from_d4rl(ds.get_dataset())`` rebuilds the same episodes.
- Where a format does not store the next observation of an episode's last step, the observation
  itself is used (the step is an episode end, so it is never bootstrapped through by a terminal-aware
  learner; with a timeout a learner that bootstraps would see a zero-motion transition).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sb3_pref.utils import DataError, check_array, read_pickle

__all__ = ["DatasetArrays", "minari_root", "read_d4rl", "read_lire", "read_minari", "read_replay_buffer", "write_minari"]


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


# ---------------------------------------------------------------------- Minari
MINARI_PREFIX = "minari:"
MINARI_SUCCESS_INFO = "success"  # the infos key to_minari writes (MetaWorld's name; read_minari also reads is_success)
MINARI_METADATA_KEY = "sb3_pref_metadata"  # our dataset metadata, as JSON, in the Minari metadata.json


def minari_root() -> Path:
    """The local Minari root: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets`` (as minari; nothing is created)."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root is not None else Path.home() / ".minari" / "datasets"


def _local_minari_ids(root: Path) -> list[str]:
    """Ids of the datasets under ``root`` (folders holding ``data/metadata.json``)."""
    if not root.is_dir():
        return []
    return sorted(str(p.parent.parent.relative_to(root)) for p in root.glob("**/data/metadata.json"))


def _minari_id_path(dataset_id: str) -> Path | None:
    """The local folder of a Minari id (``ns/name-v0``; without ``-vN`` the highest local version), or None."""
    import re

    root = minari_root()
    if re.search(r"-v\d+$", dataset_id) is None:
        versions = [(int(m.group(1)), p) for p in root.glob(f"{dataset_id}-v*") if (m := re.search(r"-v(\d+)$", p.name))]
        versions = [(v, p) for v, p in versions if (p / "data" / "metadata.json").exists()]
        return max(versions)[1] if versions else None
    path = root / dataset_id
    return path if (path / "data" / "metadata.json").exists() else None


def _resolve_minari_source(source: str | os.PathLike) -> Path:
    """A Minari folder from a path, a dataset id (``minari:`` prefix optional) in the local root, or raise."""
    text = os.fspath(source)
    is_id = isinstance(source, str) and text.startswith(MINARI_PREFIX)
    if is_id:
        text = text[len(MINARI_PREFIX) :]
    elif Path(text).exists():
        return Path(text)
    # A string that is not an existing path: a dataset id, unless it can only be a path.
    looks_like_path = not isinstance(source, str) or Path(text).is_absolute() or text.startswith((".", "~"))
    if not is_id and (looks_like_path or text.endswith((".hdf5", ".h5", ".json"))):
        raise DataError("file not found", text)
    found = _minari_id_path(text)
    if found is not None:
        return found
    import difflib

    root = minari_root()
    local = _local_minari_ids(root)
    close = difflib.get_close_matches(text, local, n=5, cutoff=0.5)
    hint = f"closest local ids: {', '.join(close)}" if close else f"local ids: {', '.join(local) or 'none'}"
    raise DataError(
        f"no such file, and no Minari dataset with id {text!r} under the local Minari root {root} "
        f"(MINARI_DATASETS_PATH); {hint}; minari download {text} fetches a remote one",
        text,
    )


def _minari_data_dir(path: Path) -> Path:
    """The folder holding ``main_data.hdf5`` and ``metadata.json`` (accepts it, its parent or the file)."""
    if path.is_file():
        path = path.parent
    if (path / "data" / "metadata.json").exists():
        return path / "data"
    if (path / "metadata.json").exists():
        return path
    raise DataError("not a Minari dataset folder (no data/metadata.json)", path)


def _flatten_obs(obs: Any, space: Any, path: Path, episode: int) -> np.ndarray:
    """Box observations as (T, dim); Dict observations concatenated in the space's key order."""
    if isinstance(obs, Mapping):
        keys = list(space.spaces.keys()) if hasattr(space, "spaces") else sorted(obs)
        parts = [np.asarray(obs[k], dtype=np.float32).reshape(len(np.asarray(obs[k])), -1) for k in keys]
        return np.concatenate(parts, axis=1)
    arr = np.asarray(obs)
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
        raise DataError(
            f"episode {episode}: observations of type {arr.dtype} cannot be read as a vector", path, "observations"
        )
    return arr.reshape(arr.shape[0], -1).astype(np.float32)


def read_minari(source: str | os.PathLike, **metadata: Any) -> DatasetArrays:
    """A Minari dataset read with minari's own reader (no hub access), by path or by dataset id.

    ``source`` is a dataset folder (``<root>/<namespace>/<name>-v0``), its ``data`` folder or ``main_data.hdf5``;
    or a dataset id (``pointmaze/random-v0``, with or without a ``minari:`` prefix; without ``-vN`` the highest
    local version) looked up in the local Minari root (``minari_root()``: ``$MINARI_DATASETS_PATH`` or
    ``~/.minari/datasets``). An existing path wins over an id. Minari stores T+1 observations per episode, so
    ``next_observations`` are exact; ``terminations`` become ``terminals`` and ``truncations`` become
    ``timeouts``. ``infos["success"]`` (or ``is_success``) is read when the dataset recorded infos. Actions must be
    a Box space. A dataset written by ``write_minari`` (``OfflineDataset.to_minari``) gives back its metadata too.
    """
    path = _resolve_minari_source(source)
    try:
        import minari
    except ImportError as exc:
        raise DataError("reading Minari datasets needs minari: pip install 'sb3-pref[minari]'", path) from exc
    data_dir = _minari_data_dir(path)
    try:
        mds = minari.MinariDataset(data_dir)
    except Exception as exc:
        raise DataError(f"minari cannot read this dataset ({type(exc).__name__}: {exc})", data_dir) from exc
    from gymnasium import spaces

    if not isinstance(mds.action_space, spaces.Box):
        raise DataError(f"only Box action spaces are supported, got {mds.action_space}", data_dir, "actions")
    eps: list[dict[str, np.ndarray]] = []
    for k, ep in enumerate(mds.iterate_episodes()):
        obs = _flatten_obs(ep.observations, mds.observation_space, data_dir, k)
        t = len(ep.rewards)
        if t == 0:
            continue
        if obs.shape[0] != t + 1:
            raise DataError(
                f"episode {k}: {obs.shape[0]} observations for {t} steps (expected {t + 1})", data_dir, "observations"
            )
        infos = ep.infos or {}
        success = next((infos[k2] for k2 in ("success", "is_success") if k2 in infos), None)
        eps.append(
            {
                "observations": obs[:-1],
                "next_observations": obs[1:],
                "actions": np.asarray(ep.actions, dtype=np.float32).reshape(t, -1),
                "rewards": np.asarray(ep.rewards, dtype=np.float32).reshape(t),
                "terminals": np.asarray(ep.terminations).reshape(t),
                "timeouts": np.asarray(ep.truncations).reshape(t),
                "successes": np.zeros(t) if success is None else np.asarray(success).reshape(-1)[-t:],
            }
        )
    if not eps:
        raise DataError("holds no episode with at least one step", data_dir, "episodes")
    cat = {key: np.concatenate([e[key] for e in eps]) for key in eps[0]}
    starts = np.concatenate([[0], np.cumsum([len(e["rewards"]) for e in eps])]).astype(np.int64)
    for key in ("observations", "next_observations", "actions", "rewards"):
        check_array(cat[key], key, path=data_dir)
    flags = {key: _flags(cat, key, data_dir, len(cat["rewards"])) for key in ("terminals", "timeouts", "successes")}
    meta = _stored_minari_metadata(data_dir)
    meta["dataset_id"] = mds.spec.dataset_id
    meta.update(_metadata("minari", path, metadata))
    env_spec = mds.spec.env_spec
    if env_spec is not None:
        meta.setdefault("env_name", env_spec.id)
    terminals = flags["terminals"]
    assert terminals is not None
    return _assemble(
        cat["observations"],
        cat["actions"],
        cat["rewards"],
        cat["next_observations"],
        terminals,
        flags["timeouts"] & ~terminals,  # type: ignore[operator]
        flags["successes"],
        starts,
        meta,
        data_dir,
    )


def _stored_minari_metadata(data_dir: Path) -> dict[str, Any]:
    """The metadata ``write_minari`` stored in the dataset's metadata.json ({} for other datasets)."""
    import json

    try:
        raw = json.loads((data_dir / "metadata.json").read_text()).get(MINARI_METADATA_KEY)
        stored = json.loads(raw) if isinstance(raw, str) else None
    except (OSError, ValueError):
        return {}
    return dict(stored) if isinstance(stored, dict) else {}


def _minari_env(env: Any, metadata: Mapping[str, Any]) -> Any:
    """The gymnasium env to record in a Minari dataset: ``env`` itself, or made from an id / ``EnvSpec`` (``env``,
    else ``metadata["env"]`` or ``["env_name"]``); None when there is none or it cannot be made (with a warning).

    A dataset of ours without ``env`` is made as it was collected (``_metadata_env``: the real id and kwargs).
    Another name is made with ``gym.make``: a registered gymnasium id as it is, else our task id
    ``sb3_pref/<name>-v0`` (registered by ``import sb3_pref``).
    """
    import warnings

    import gymnasium as gym

    if env is not None and not isinstance(env, (str, gym.envs.registration.EnvSpec)):
        return env
    name = env if env is not None else (metadata.get("env") or metadata.get("env_name"))
    if name is None:
        return None
    try:
        if isinstance(name, gym.envs.registration.EnvSpec):
            return gym.make(name)
        if env is None and (made := _metadata_env(metadata)) is not None:
            return made
        ids = [str(name), f"sb3_pref/{name}-v0"]
        registered = next((i for i in ids if i in gym.registry), None)
        if registered is None:
            raise LookupError(f"neither {ids[0]!r} nor {ids[1]!r} is a registered gymnasium id (import sb3_pref.envs?)")
        return gym.make(registered)
    except Exception as exc:
        if env is not None:
            raise DataError(f"cannot make the env {name!r} ({type(exc).__name__}: {exc})", field="env") from exc
        warnings.warn(
            f"to_minari: the dataset's env {name!r} cannot be made here ({type(exc).__name__}: {exc}); the Minari "
            "dataset records no env spec and unbounded Box spaces (pass env=make_env(name) to record one)",
            stacklevel=3,
        )
        return None


# make_point_dataset's PointReach arguments, which it records flat in the metadata when they are given.
_POINT_ENV_ARGS = ("goal", "step_size", "success_radius", "success_bonus", "terminate_on_success")
_POINT_SOURCE = "sb3_pref.envs.point.make_point_dataset"
_COLLECT_SOURCES = ("scripted", "sac", "policy")


def _metadata_env(metadata: Mapping[str, Any]) -> Any:
    """The env a dataset of ours came from, rebuilt from its metadata with the same arguments, or None.

    ``collect_dataset``: ``make_env(env, seed=seed, **env_kwargs)``, the env it stepped. ``make_point_dataset``
    (``env`` is ``sb3_pref/PointReach-v0``, the raw class): ``make_env("point-reach", **its PointReach arguments)``,
    so the recorded spec is ``sb3_pref/point-reach-v0`` with e.g. ``terminate_on_success=False``.
    """
    from sb3_pref.envs.make import make_env

    source = metadata.get("source")
    if source == _POINT_SOURCE:
        from sb3_pref.envs.point import MAX_EPISODE_STEPS

        kwargs = {k: metadata[k] for k in _POINT_ENV_ARGS if k in metadata}
        steps = metadata.get("max_episode_steps", MAX_EPISODE_STEPS)
        if steps != MAX_EPISODE_STEPS:
            kwargs["max_episode_steps"] = steps
        if isinstance(kwargs.get("goal"), list):
            kwargs["goal"] = tuple(kwargs["goal"])
        return make_env("point-reach", **kwargs)
    if source in _COLLECT_SOURCES and isinstance(metadata.get("env_kwargs"), Mapping) and "env" in metadata:
        seed = metadata.get("seed")
        return make_env(str(metadata["env"]), seed=None if seed is None else int(seed), **dict(metadata["env_kwargs"]))
    return None


def write_minari(
    dataset: Any,
    dataset_id: str,
    env: Any = None,
    *,
    algorithm_name: str | None = None,
    author: str | set[str] | None = None,
    author_email: str | set[str] | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    eval_env: Any = None,
    data_format: str | None = None,
) -> Path:
    """Write ``dataset`` (an ``OfflineDataset``) as the Minari dataset ``dataset_id`` in the local Minari root.

    Uses ``minari.create_dataset_from_buffers``: one ``EpisodeBuffer`` per episode with its T+1 observations
    (the episode's observations, then the last step's next observation), actions, rewards, ``terminations``
    (``terminals``), ``truncations`` (``timeouts``) and ``infos["success"]`` (T+1 flags: False at the reset, then
    ``successes``). The dataset's metadata is kept as JSON under ``metadata.json["sb3_pref_metadata"]``, so
    ``read_minari`` gives the same arrays, episodes and metadata back.

    :param env: the env the data comes from: a gymnasium env (``make_env(name)``), a gymnasium id, a ``make_env``
        task name (made as ``sb3_pref/<name>-v0``, registered by ``import sb3_pref.envs``) or an ``EnvSpec``; None:
        ``dataset.metadata["env"]`` if it can be made so. Its spec (``sb3_pref/<task>-v0`` for our tasks) and its
        spaces are recorded; without one the spaces are unbounded float32 Boxes of the data's widths.
    :param algorithm_name, author, author_email, code_permalink, description, eval_env, data_format: passed to
        minari (``description`` defaults to the dataset's name, ``algorithm_name`` to its ``source``).
    :returns: the dataset folder (``<root>/<dataset_id>``); ``minari.load_dataset(dataset_id)`` opens it.
    :raises DataError: minari missing, a malformed or taken id, an env whose spaces do not fit the data, or an
        episode whose ``next_observations`` do not follow its ``observations`` (Minari stores one sequence).
    """
    import json
    import shutil
    import warnings

    try:
        import minari
        from minari.data_collector.episode_buffer import EpisodeBuffer
        from minari.dataset.minari_dataset import parse_dataset_id
    except ImportError as exc:
        raise DataError("writing Minari datasets needs minari: pip install 'sb3-pref[minari]'", field="dataset_id") from exc
    from gymnasium import spaces

    if not isinstance(dataset_id, str):
        raise DataError(f"must be a string, got {type(dataset_id).__name__}", field="dataset_id")
    if dataset_id.startswith(MINARI_PREFIX):
        dataset_id = dataset_id[len(MINARI_PREFIX) :]
    try:
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise DataError(f"{exc}", field="dataset_id") from exc
    target = minari_root() / dataset_id
    if target.exists():
        raise DataError(
            f"a Minari dataset {dataset_id!r} already exists at {target}; pick another id or version, or delete it "
            f"(minari.delete_dataset({dataset_id!r}))",
            field="dataset_id",
        )
    starts = dataset.episode_starts
    obs, nxt = dataset.observations, dataset.next_observations
    # Within an episode the next observation of step t must be the observation of step t + 1.
    inner = np.ones(len(obs), dtype=bool)
    inner[starts[1:] - 1] = False
    gap = inner & np.any(nxt != np.roll(obs, -1, axis=0), axis=1)
    if np.any(gap):
        row = int(np.argmax(gap))
        raise DataError(
            f"row {row}: next_observations differ from the next row's observations inside an episode; Minari stores "
            "one observation sequence per episode, so this dataset cannot be written without changing it",
            field="next_observations",
        )
    meta = dict(dataset.metadata)
    env_obj = _minari_env(env, meta)
    made_here = env_obj is not None and env_obj is not env
    try:
        if env_obj is not None:
            for what, space, width in (
                ("observation", env_obj.observation_space, dataset.obs_dim),
                ("action", env_obj.action_space, dataset.act_dim),
            ):
                if not isinstance(space, spaces.Box) or space.shape != (width,):
                    raise DataError(f"the env's {what} space {space} does not fit the data's width {width}", field="env")
        obs_space = spaces.Box(-np.inf, np.inf, (dataset.obs_dim,), np.float32)
        act_space = spaces.Box(-np.inf, np.inf, (dataset.act_dim,), np.float32)
        buffers = []
        for i in range(dataset.n_episodes):
            a, b = int(starts[i]), int(starts[i + 1])
            buffers.append(
                EpisodeBuffer(
                    id=i,
                    observations=np.concatenate([obs[a:b], nxt[b - 1 : b]]),
                    actions=dataset.actions[a:b],
                    rewards=dataset.rewards[a:b],
                    terminations=dataset.terminals[a:b],
                    truncations=dataset.timeouts[a:b],
                    infos={MINARI_SUCCESS_INFO: np.concatenate([[False], dataset.successes[a:b]])},
                )
            )
        name = meta.get("name")
        source = meta.get("source")
        with warnings.catch_warnings():
            # minari warns for every field left None (author, permalink, ...); a conversion has none to give.
            warnings.filterwarnings("ignore", message=r".*(is set to None|env_spec is None)", category=UserWarning)
            try:
                mds = minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=env_obj,
                    eval_env=eval_env,
                    algorithm_name=algorithm_name if algorithm_name is not None else (str(source) if source else None),
                    author=author,
                    author_email=author_email,
                    code_permalink=code_permalink,
                    action_space=None if env_obj is not None else act_space,
                    observation_space=None if env_obj is not None else obs_space,
                    description=description if description is not None else (str(name) if name else None),
                    data_format=data_format,
                )
                mds.storage.update_metadata({MINARI_METADATA_KEY: json.dumps(meta, default=str)})
            except Exception as exc:
                if target.exists():
                    shutil.rmtree(target)  # no half-written dataset under the id
                raise DataError(f"minari could not write the dataset ({type(exc).__name__}: {exc})", target) from exc
    finally:
        if made_here:
            env_obj.close()
    return target


# ---------------------------------------------------------------------- SB3 replay buffer
def read_replay_buffer(buffer: Any, **metadata: Any) -> DatasetArrays:
    """An SB3 ``ReplayBuffer`` (any ``n_envs``; ``optimize_memory_usage`` either way).

    Rows are read in time order (from ``pos`` when the buffer is ``full``), each env's column on its own,
    envs one after another. An episode ends at ``dones``; ``timeouts`` (recorded when the buffer handles
    timeout termination) mark time-limit ends, and the other dones are ``terminals``. The rows after the
    last done of a column form a final, unfinished episode (ended by a timeout). With
    ``optimize_memory_usage`` SB3 keeps no next observation for a done step (the next slot holds the reset
    observation), so that step gets its own observation; and with a full buffer the oldest slot is dropped
    (it only holds a next observation), as SB3's own sampler does.
    """
    from stable_baselines3.common.buffers import ReplayBuffer

    if not isinstance(buffer, ReplayBuffer):
        raise DataError(f"expected a stable_baselines3 ReplayBuffer, got {type(buffer).__name__}", field="buffer")
    if isinstance(buffer.observations, dict):
        raise DataError("dict observations (DictReplayBuffer) are not supported", field="observations")
    size = buffer.buffer_size if buffer.full else buffer.pos
    optimize = bool(buffer.optimize_memory_usage)
    if optimize:
        # Slot ``pos`` of a full buffer holds only the next observation of the newest row.
        order = (np.arange(1, size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    else:
        order = (np.arange(size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    if order.size == 0:
        raise DataError("the replay buffer is empty", field="buffer")
    timeouts_all = getattr(buffer, "timeouts", None)
    handles_timeouts = bool(getattr(buffer, "handle_timeout_termination", False)) and timeouts_all is not None

    eps: list[dict[str, np.ndarray]] = []
    for env in range(buffer.n_envs):
        obs = buffer.observations[order, env].reshape(order.size, -1).astype(np.float32)
        dones = buffer.dones[order, env].astype(bool)
        tmo = timeouts_all[order, env].astype(bool) if handles_timeouts else np.zeros(order.size, dtype=bool)
        if optimize:
            nxt = buffer.observations[(order + 1) % buffer.buffer_size, env].reshape(order.size, -1).astype(np.float32)
            nxt[dones] = obs[dones]
        else:
            nxt = buffer.next_observations[order, env].reshape(order.size, -1).astype(np.float32)
        eps.append(
            {
                "observations": obs,
                "next_observations": nxt,
                "actions": buffer.actions[order, env].reshape(order.size, -1).astype(np.float32),
                "rewards": buffer.rewards[order, env].astype(np.float32),
                "terminals": dones & ~tmo,
                "timeouts": dones & tmo,
                "ends": dones,
            }
        )
    starts_parts, offset = [], 0
    for e in eps:
        s = _starts_from_ends(e["ends"])
        starts_parts.append(s[:-1] + offset)
        offset += len(e["ends"])
    starts = np.concatenate([*starts_parts, [offset]]).astype(np.int64)
    cat = {key: np.concatenate([e[key] for e in eps]) for key in eps[0]}
    for key in ("observations", "next_observations", "actions", "rewards"):
        check_array(cat[key], key, path="<ReplayBuffer>")
    meta = _metadata("sb3_replay_buffer", None, metadata)
    meta.update(n_envs=int(buffer.n_envs), optimize_memory_usage=optimize)
    return _assemble(
        cat["observations"],
        cat["actions"],
        cat["rewards"],
        cat["next_observations"],
        cat["terminals"],
        cat["timeouts"],
        None,
        starts,
        meta,
        "<ReplayBuffer>",
    )
