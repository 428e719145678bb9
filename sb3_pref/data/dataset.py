"""``OfflineDataset``: episodes of an offline dataset, stored flat with episode offsets.

Every stage shares this type. Ground-truth ``rewards`` are kept for the scripted teacher and for
diagnostics only; training code receives learned rewards through ``get_dataset(rewards=...)``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset_readers import (
    DatasetArrays,
    read_d4rl,
    read_lire,
    read_minari,
    read_replay_buffer,
    write_minari,
)
from sb3_pref.utils import DataError, atomic_path, check_array

# The paper's split by episode index (LiRE): i % 5 in {0,1,2,3} train, i % 10 == 4 val, i % 10 == 9 test.
SPLITS = ("train", "val", "test", "all")

_NPZ_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")


@dataclass
class OfflineDataset:
    """Episodes of (s, a, r, s', terminal, timeout, success), stored flat.

    Episode ``i`` occupies rows ``episode_starts[i]:episode_starts[i + 1]``. ``physics_states`` (optional, float64
    ``(N, state_dim)``) is the simulator's state at each row's observation, recorded by ``collect_dataset`` for
    DMControl and gymnasium MuJoCo envs (layout in ``metadata["physics_state"]``); the labeling page replays it.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    successes: np.ndarray
    episode_starts: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    physics_states: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_episodes(cls, episodes: list[dict[str, np.ndarray]], metadata: dict[str, Any] | None = None) -> OfflineDataset:
        """Build from a list of per-episode dicts with keys observations, actions, rewards,
        next_observations, terminals, timeouts and (optional) successes and physics_states (kept if every episode
        has them)."""
        if not episodes:
            raise DataError("no episodes given", field="episodes")
        lengths = [len(ep["actions"]) for ep in episodes]
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)

        def cat(key: str, dtype: Any, default: Any = None) -> np.ndarray:
            parts = []
            for ep, n in zip(episodes, lengths, strict=True):
                if key in ep:
                    parts.append(np.asarray(ep[key], dtype=dtype))
                elif default is not None:
                    parts.append(np.full(n, default, dtype=dtype))
                else:
                    raise DataError("missing in an episode", field=key)
            return np.concatenate(parts, axis=0)

        return cls(
            observations=cat("observations", np.float32),
            actions=cat("actions", np.float32),
            rewards=cat("rewards", np.float32),
            next_observations=cat("next_observations", np.float32),
            terminals=cat("terminals", bool, False),
            timeouts=cat("timeouts", bool, False),
            successes=cat("successes", bool, False),
            episode_starts=starts,
            metadata=dict(metadata or {}),
            physics_states=cat("physics_states", np.float64) if all("physics_states" in ep for ep in episodes) else None,
        )

    @classmethod
    def concatenate(cls, datasets: Sequence[OfflineDataset], metadata: dict[str, Any] | None = None) -> OfflineDataset:
        """The episodes of ``datasets`` one after another, in order (LiRE's files: several SAC runs' buffers).
        ``physics_states`` are kept if every dataset has them; ``metadata`` is the new dataset's."""
        if not datasets:
            raise DataError("no datasets given", field="datasets")
        first = datasets[0]
        for i, d in enumerate(datasets[1:], start=1):
            for name in ("obs_dim", "act_dim"):
                if getattr(d, name) != getattr(first, name):
                    raise DataError(f"dataset {i} has {name} {getattr(d, name)}, dataset 0 has {getattr(first, name)}",
                                    field=name)  # fmt: skip
        offsets = np.cumsum([0] + [len(d) for d in datasets[:-1]])
        states = [d.physics_states for d in datasets]
        return cls(
            **{k: np.concatenate([getattr(d, k) for d in datasets]) for k in _NPZ_FIELDS},
            episode_starts=np.concatenate([[0]] + [d.episode_starts[1:] + o for d, o in zip(datasets, offsets, strict=True)]),
            metadata=dict(metadata or {}),
            physics_states=None if any(s is None for s in states) else np.concatenate(states),
        )

    def validate(self, path: str | os.PathLike | None = None) -> None:
        """Check shapes, dtypes and finiteness; raise ``DataError`` naming the field."""
        self.observations = check_array(self.observations, "observations", ndim=2, path=path, dtype=np.float32)
        n = self.observations.shape[0]
        if n == 0:
            raise DataError("dataset has no transitions", path, "observations")
        self.actions = check_array(self.actions, "actions", ndim=2, length=n, path=path, dtype=np.float32)
        self.rewards = check_array(self.rewards, "rewards", ndim=1, length=n, path=path, dtype=np.float32)
        self.next_observations = check_array(
            self.next_observations, "next_observations", ndim=2, length=n, path=path, dtype=np.float32
        )
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise DataError(
                f"width {self.next_observations.shape[1]} does not match observations width {self.observations.shape[1]}",
                path,
                "next_observations",
            )
        for name in ("terminals", "timeouts", "successes"):
            arr = check_array(getattr(self, name), name, ndim=1, length=n, path=path)
            if arr.dtype != bool:
                if not np.all(np.isin(arr, (0, 1))):
                    raise DataError("must hold only 0/1 or booleans", path, name)
                arr = arr.astype(bool)
            setattr(self, name, arr)
        starts = check_array(self.episode_starts, "episode_starts", ndim=1, path=path)
        if not np.issubdtype(starts.dtype, np.integer):
            raise DataError(f"must be integers, got {starts.dtype}", path, "episode_starts")
        starts = starts.astype(np.int64)
        if len(starts) < 2 or starts[0] != 0 or starts[-1] != n or np.any(np.diff(starts) <= 0):
            raise DataError(f"must rise strictly from 0 to {n} (the number of transitions)", path, "episode_starts")
        self.episode_starts = starts
        if self.physics_states is not None:
            self.physics_states = check_array(self.physics_states, "physics_states", ndim=2, length=n, path=path,
                                              dtype=np.float64)

    # ------------------------------------------------------------------ shape
    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def n_episodes(self) -> int:
        return len(self.episode_starts) - 1

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self.episode_starts)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_returns(self) -> np.ndarray:
        """Ground-truth return of each episode."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts[:-1])

    @property
    def episode_successes(self) -> np.ndarray:
        """Whether each episode succeeds at any step (the paper's protocol)."""
        return np.maximum.reduceat(self.successes, self.episode_starts[:-1]).astype(bool)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """One episode as a dict of arrays (views)."""
        self._check_episode(np.asarray([i]))
        a, b = self.episode_starts[i], self.episode_starts[i + 1]
        return {k: getattr(self, k)[a:b] for k in _NPZ_FIELDS}

    # ------------------------------------------------------------------ splits and segments
    def split_episodes(self, split: str = "train") -> np.ndarray:
        """Episode indices of a split: the paper's i % 5 < 4 train, i % 10 == 4 val, i % 10 == 9 test."""
        idx = np.arange(self.n_episodes)
        if split == "train":
            return idx[idx % 5 < 4]
        if split == "val":
            return idx[idx % 10 == 4]
        if split == "test":
            return idx[idx % 10 == 9]
        if split == "all":
            return idx
        raise DataError(f"unknown split {split!r}; expected one of {SPLITS}", field="split")

    def _check_episode(self, episodes: np.ndarray) -> None:
        if episodes.size and (episodes.min() < 0 or episodes.max() >= self.n_episodes):
            bad = episodes[(episodes < 0) | (episodes >= self.n_episodes)][0]
            raise DataError(f"episode index {int(bad)} is out of range [0, {self.n_episodes})", field="episode")

    def segment_indices(self, episodes: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
        """Global row indices, shape (M, length), of segments addressed by (episode, start)."""
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        starts = np.asarray(starts, dtype=np.int64).reshape(-1)
        if episodes.shape != starts.shape:
            raise DataError(f"{episodes.shape[0]} episodes but {starts.shape[0]} starts", field="start")
        self._check_episode(episodes)
        lens = self.episode_lengths[episodes]
        bad = (starts < 0) | (starts + length > lens)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise DataError(
                f"segment (episode {int(episodes[i])}, start {int(starts[i])}, length {length}) "
                f"does not fit in an episode of {int(lens[i])} steps",
                field="start",
            )
        return (self.episode_starts[episodes] + starts)[:, None] + np.arange(length)[None, :]

    def locate(self, global_starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map flat row indices (as in LiRE's files) to (episode, start within episode)."""
        g = np.asarray(global_starts, dtype=np.int64).reshape(-1)
        if g.size and (g.min() < 0 or g.max() >= len(self)):
            bad = g[(g < 0) | (g >= len(self))][0]
            raise DataError(f"row index {int(bad)} is out of range [0, {len(self)})", field="index")
        ep = np.searchsorted(self.episode_starts, g, side="right") - 1
        return ep, g - self.episode_starts[ep]

    def valid_starts(self, length: int, split: str = "train") -> tuple[np.ndarray, np.ndarray]:
        """All (episode, start) pairs of windows of ``length`` steps inside episodes of ``split``."""
        eps = self.split_episodes(split)
        counts = np.maximum(self.episode_lengths[eps] - length + 1, 0)
        ep_rep = np.repeat(eps, counts)
        offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        return ep_rep, offs

    def sample_segments(
        self, n: int, length: int = 25, split: str = "train", rng: np.random.Generator | int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``n`` random windows: a random episode of ``split``, then a random start (with replacement)."""
        rng = np.random.default_rng(rng)
        eps = self.split_episodes(split)
        eps = eps[self.episode_lengths[eps] >= length]
        if eps.size == 0:
            raise DataError(f"no episode in split {split!r} is at least {length} steps long", field="segment_length")
        ep = rng.choice(eps, size=n)
        start = rng.integers(0, self.episode_lengths[ep] - length + 1)
        return ep.astype(np.int64), start.astype(np.int64)

    def segment_returns(
        self, episodes: np.ndarray, starts: np.ndarray, length: int, rewards: np.ndarray | None = None
    ) -> np.ndarray:
        """Sum of (ground-truth, or the given per-step) rewards over each segment."""
        r = self.rewards if rewards is None else np.asarray(rewards)
        return r[self.segment_indices(episodes, starts, length)].sum(axis=1)

    # ------------------------------------------------------------------ views
    def transitions(self, rewards: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """D4RL ``qlearning_dataset`` view: observations, actions, next_observations, rewards, terminals.

        ``terminals`` marks true environment ends (no bootstrapping); time-limit ends are in ``timeouts``.
        """
        r = self.rewards if rewards is None else check_array(rewards, "rewards", ndim=1, length=len(self)).astype(np.float32)
        return {
            "observations": self.observations,
            "actions": self.actions,
            "next_observations": self.next_observations,
            "rewards": r,
            "terminals": self.terminals.astype(np.float32),
            "timeouts": self.timeouts.astype(np.float32),
        }

    def get_dataset(self, rewards: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """D4RL-style dict (``env.get_dataset()``), with ground-truth or the given rewards."""
        out = self.transitions(rewards)
        out["successes"] = self.successes.astype(np.float32)
        return out

    def subset(self, episodes: np.ndarray) -> OfflineDataset:
        """A new dataset holding only the given episodes, in the given order."""
        episodes = np.asarray(episodes, dtype=np.int64)
        self._check_episode(episodes)
        idx = np.concatenate([np.arange(self.episode_starts[e], self.episode_starts[e + 1]) for e in episodes])
        lengths = self.episode_lengths[episodes]
        return OfflineDataset(
            **{k: getattr(self, k)[idx] for k in _NPZ_FIELDS},
            episode_starts=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            metadata=dict(self.metadata, subset_of=self.metadata.get("name")),
            physics_states=None if self.physics_states is None else self.physics_states[idx],
        )

    def summary(self) -> dict[str, Any]:
        """The dataset card's figures."""
        ret = self.episode_returns
        return {
            "episodes": self.n_episodes,
            "transitions": len(self),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "episode_length": {"min": int(self.episode_lengths.min()), "max": int(self.episode_lengths.max())},
            "return": {"min": float(ret.min()), "median": float(np.median(ret)), "max": float(ret.max())},
            "success_fraction": float(self.episode_successes.mean()),
            **self.return_success_figures(),
        }

    def return_success_figures(self, top: float = 0.1, rewards: np.ndarray | None = None) -> dict[str, float | None]:
        """How well the ground-truth return (or the return of per-step ``rewards``, e.g. a learned reward's) ranks
        the successful episodes first, which is what a return-maximising learner (IQL) needs from the data: the
        success fraction of the ``top`` share of episodes by return, and the correlation of episode return with
        success (point-biserial; None when every episode succeeds or none does)."""
        success = self.episode_successes
        if rewards is None:
            ret = self.episode_returns
        else:
            rewards = np.asarray(rewards, dtype=np.float64)
            if rewards.shape != (len(self),):
                raise DataError(f"rewards: expected shape ({len(self)},), got {rewards.shape}")
            ret = np.add.reduceat(rewards, self.episode_starts[:-1])
        n_top = max(1, round(top * self.n_episodes))
        best = np.argsort(-ret, kind="stable")[:n_top]
        spread = success.any() and not success.all() and ret.std() > 0
        return {
            "success_among_top_returns": float(success[best].mean()),
            "return_success_correlation": float(np.corrcoef(ret, success)[0, 1]) if spread else None,
        }

    # ------------------------------------------------------------------ persistence
    def fingerprint(self) -> str:
        """A hash of every row of every array (ground-truth rewards included: the teacher's labels depend on them).
        Label files written by ``PreferenceDataset.save`` record it, and the stage cache keys on it."""
        import hashlib

        h = hashlib.sha256()
        for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode_starts"):
            arr = np.ascontiguousarray(getattr(self, name))
            h.update(f"{name}{arr.dtype}{arr.shape}".encode())
            h.update(arr.data)
        return h.hexdigest()[:20]

    def save(self, path: str | os.PathLike, force: bool = True) -> Path:
        """Write a compressed ``.npz`` atomically (a temp file renamed into place)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
        arrays = {k: getattr(self, k) for k in _NPZ_FIELDS}
        arrays["episode_starts"] = self.episode_starts
        arrays["metadata"] = np.asarray(json.dumps(self.metadata, default=str))
        if self.physics_states is not None:  # optional: a dataset without it saves the same bytes as before
            arrays["physics_states"] = self.physics_states
        with atomic_path(path, force=force) as tmp:
            _write_npz(tmp, arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> OfflineDataset:
        """Load a native ``.npz``; other formats have their own ``from_*`` importers."""
        path = Path(path)
        if not path.exists():
            raise DataError("file not found", path)
        try:
            npz = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise DataError(f"not a readable .npz file ({exc})", path) from exc
        with npz:
            missing = [k for k in (*_NPZ_FIELDS, "episode_starts") if k not in npz.files]
            if missing:
                raise DataError(f"missing keys {missing}; found {sorted(npz.files)}", path, missing[0])
            arrays = {}
            for key in (*_NPZ_FIELDS, "episode_starts", "metadata", "physics_states"):
                if key not in npz.files:
                    continue
                try:
                    arrays[key] = npz[key]
                except ValueError as exc:
                    if "allow_pickle" in str(exc):  # an object array: it would need pickle
                        raise DataError("holds a non-numeric (object) array, which needs pickle to load", path, key) from exc
                    raise DataError(f"cannot be read ({exc})", path, key) from exc
                except Exception as exc:  # a damaged member (bad CRC, truncated)
                    raise DataError(f"cannot be read ({type(exc).__name__}: {exc})", path, key) from exc
        meta: Any = {}
        if "metadata" in arrays:
            try:
                meta = json.loads(str(arrays.pop("metadata")))
            except ValueError as exc:
                raise DataError(f"is not valid JSON ({exc})", path, "metadata") from exc
            if not isinstance(meta, dict):
                raise DataError(f"must be a JSON object, got {type(meta).__name__}", path, "metadata")
        return cls._from_arrays(DatasetArrays(arrays, meta, path))

    @classmethod
    def _from_arrays(cls, read: DatasetArrays) -> OfflineDataset:
        """The dataset over arrays already in the stored layout (no copies), validated."""
        ds = cls.__new__(cls)
        for k, v in read.arrays.items():
            setattr(ds, k, v)
        ds.metadata = read.metadata
        ds.validate(read.path)
        return ds

    # Foreign formats: sb3_pref.data.dataset_readers parses them into arrays (arguments there, docs/formats.md).
    @classmethod
    def from_lire(cls, path: str | os.PathLike | Sequence[str | os.PathLike], **kwargs: Any) -> OfflineDataset:
        """LiRE replay-buffer pickle (dict of observations, next_observations, actions, rewards, dones[, success])."""
        return cls._from_arrays(read_lire(path, **kwargs))

    @classmethod
    def from_d4rl(cls, source: str | os.PathLike | Mapping[str, Any], **kwargs: Any) -> OfflineDataset:
        """D4RL-style dict or HDF5 file (observations, actions, rewards, terminals, timeouts)."""
        return cls._from_arrays(read_d4rl(source, **kwargs))

    @classmethod
    def from_minari(cls, dataset: str | os.PathLike, **kwargs: Any) -> OfflineDataset:
        """A Minari dataset: a local folder (or its ``data`` folder, or ``main_data.hdf5``), or a dataset id
        (``"pointmaze/random-v0"``, ``"minari:pointmaze/random-v0"``) looked up in the local Minari root
        (``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``); see ``dataset_readers.read_minari``."""
        return cls._from_arrays(read_minari(dataset, **kwargs))

    def to_minari(self, dataset_id: str, env: Any = None, **kwargs: Any) -> Path:
        """Write this dataset as the Minari dataset ``dataset_id`` in the local Minari root; return its folder.

        ``from_minari(dataset_id)`` reads it back: the same arrays, episodes, successes and metadata. ``env`` (default:
        the one named in ``metadata["env"]``) gives the spec and spaces recorded; see ``dataset_readers.write_minari``
        for the other keyword arguments (``author``, ``description``, ...).
        """
        return write_minari(self, dataset_id, env, **kwargs)

    @classmethod
    def from_replay_buffer(cls, buffer: Any, **kwargs: Any) -> OfflineDataset:
        """An SB3 ``ReplayBuffer`` (episodes split at dones)."""
        return cls._from_arrays(read_replay_buffer(buffer, **kwargs))


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` with a fixed timestamp on every member (numpy stamps the current time), so that the
    same arrays give the same bytes; ``np.load`` reads it as usual."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buffer.getvalue())
