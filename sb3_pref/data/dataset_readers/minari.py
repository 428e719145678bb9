"""Minari datasets: ``read_minari`` (a local folder or ``minari:<id>``) and ``write_minari`` (``OfflineDataset.to_minari``)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset_readers._common import DatasetArrays, _flags, _assemble, _metadata
from sb3_pref.utils import DataError, check_array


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
_POINT_EPISODE_STEPS = 50  # sb3_pref.envs.point.MAX_EPISODE_STEPS (tests/test_minari.py checks they agree)


# sb3_pref.envs sets this to make_env when it is imported (``import sb3_pref`` imports it): this layer sits below
# the envs, so it is handed the factory instead of importing it.
MAKE_ENV: Any = None


def _metadata_env(metadata: Mapping[str, Any]) -> Any:
    """The env a dataset of ours came from, rebuilt from its metadata with the same arguments, or None.

    ``collect_dataset``: ``make_env(env, seed=seed, **env_kwargs)``, the env it stepped. ``make_point_dataset``
    (``env`` is ``sb3_pref/PointReach-v0``, the raw class): ``make_env("point-reach", **its PointReach arguments)``,
    so the recorded spec is ``sb3_pref/point-reach-v0`` with e.g. ``terminate_on_success=False``.
    """
    if MAKE_ENV is None:
        return None
    source = metadata.get("source")
    if source == _POINT_SOURCE:
        kwargs = {k: metadata[k] for k in _POINT_ENV_ARGS if k in metadata}
        steps = metadata.get("max_episode_steps", _POINT_EPISODE_STEPS)
        if steps != _POINT_EPISODE_STEPS:
            kwargs["max_episode_steps"] = steps
        if isinstance(kwargs.get("goal"), list):
            kwargs["goal"] = tuple(kwargs["goal"])
        return MAKE_ENV("point-reach", **kwargs)
    if source in _COLLECT_SOURCES and isinstance(metadata.get("env_kwargs"), Mapping) and "env" in metadata:
        seed = metadata.get("seed")
        return MAKE_ENV(str(metadata["env"]), seed=None if seed is None else int(seed), **dict(metadata["env_kwargs"]))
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
