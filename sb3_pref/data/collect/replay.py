"""A dataset as its env's actions: ``export_actions`` keeps a collected dataset's actions, episode lengths, metadata
and card (a few per cent of the ``.npz``); ``replay_actions`` rebuilds the dataset from them by stepping a fresh
env made as the collection made it, without the policy or SAC that chose the actions.

This works for a dataset whose episodes are consecutive episodes of one env seeded once at its first reset: a SAC
run (whole or a prefix of whole episodes, as a LiRE-style cut) or a sequential rollout. A MuJoCo env's next
observation depends only on its state and the action, so the rebuilt arrays are the collected ones wherever the
env's arithmetic is; the record holds the dataset's fingerprint and one hash per episode, and a rebuild that
differs names the first episode that does. Minutes of env steps stand in for hours of SAC updates.

The record is a ``.npz`` of plain arrays and JSON strings: no pickle is read.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.collect.cache import card_path, dataset_card, format_card
from sb3_pref.data.collect.rollouts import _PhysicsStateRecorder, _progress_bar, _Recorder, open_env
from sb3_pref.data.dataset import OfflineDataset, _write_npz
from sb3_pref.utils import DataError, atomic_path

FORMAT = "sb3-pref actions 1"
_KEYS = ("format", "actions", "episode_lengths", "episode_hashes", "fingerprint", "metadata", "card")


def episode_hashes(dataset: OfflineDataset) -> np.ndarray:
    """One short hash per episode of what the env gives back (observations, rewards, next observations, ends)."""
    out = []
    for a, b in zip(dataset.episode_starts[:-1], dataset.episode_starts[1:], strict=True):
        h = hashlib.sha256()
        for name in ("observations", "rewards", "next_observations", "terminals", "timeouts"):
            h.update(np.ascontiguousarray(getattr(dataset, name)[a:b]).data)
        out.append(h.hexdigest()[:16])
    return np.array(out, dtype="<U16")


def _npz(path: str | os.PathLike, force: bool) -> Path:
    """``path`` with the ``.npz`` suffix, refused when it exists and ``force`` is not given."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    if path.exists() and not force:
        raise DataError("already exists; pass --force to overwrite it", path)
    return path


def _replayable(metadata: dict[str, Any], where: str | os.PathLike) -> None:
    """Refuse a dataset that is not one env's consecutive episodes from one seeded reset."""
    params = metadata.get("params") or {}
    if "env" not in metadata or "seed" not in metadata:
        raise DataError("has no env and seed in its metadata (not a dataset collected by sb3-pref)", where, "metadata")
    if metadata.get("run_seeds"):
        raise DataError(f"holds {len(metadata['run_seeds'])} SAC runs, each from its own seed; export each run",
                        where, "run_seeds")  # fmt: skip
    if "keep_last" in params:
        raise DataError("keeps only the newest episodes of its run (keep_last), so its first episode is not the "
                        "run's first", where, "keep_last")  # fmt: skip


def export_actions(dataset: str | os.PathLike | OfflineDataset, out: str | os.PathLike, force: bool = False) -> Path:
    """Write ``dataset``'s action record to ``out`` (``.npz``); returns its path. Never overwrites without ``force``."""
    out = _npz(out, force)
    source = dataset if isinstance(dataset, OfflineDataset) else OfflineDataset.load(dataset)
    where = source.metadata.get("name", "dataset") if isinstance(dataset, OfflineDataset) else dataset
    _replayable(source.metadata, where)
    if source.actions.dtype != np.float32:
        raise DataError(f"actions are {source.actions.dtype}; a record replays float32 actions", where, "actions")
    card: dict[str, Any] = {}
    if not isinstance(dataset, OfflineDataset) and card_path(dataset).is_file():
        card = json.loads(card_path(dataset).read_text())
    arrays = {
        "format": np.asarray(FORMAT),
        "actions": np.ascontiguousarray(source.actions),
        "episode_lengths": source.episode_lengths.astype(np.int64),
        "episode_hashes": episode_hashes(source),
        "fingerprint": np.asarray(source.fingerprint()),
        "metadata": np.asarray(json.dumps(source.metadata, default=str)),
        "card": np.asarray(json.dumps(card, default=str)),
    }
    with atomic_path(out, force=force) as tmp:
        _write_npz(tmp, arrays)
    return out


def read_actions(path: str | os.PathLike) -> dict[str, Any]:
    """An action record's arrays and JSON fields, checked."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in _KEYS if k not in npz.files]
            if missing:
                raise DataError(f"missing keys {missing}; not an action record (sb3-pref actions export)", path, missing[0])
            arrays = {k: npz[k] for k in _KEYS}
    except DataError:
        raise
    except Exception as exc:  # not a zip, a damaged member, an object array
        raise DataError(f"not a readable action record ({type(exc).__name__}: {exc})", path) from exc
    if str(arrays["format"]) != FORMAT:
        raise DataError(f"format {str(arrays['format'])!r}; this version reads {FORMAT!r}", path, "format")
    record: dict[str, Any] = {"path": path, "fingerprint": str(arrays["fingerprint"])}
    for key in ("metadata", "card"):
        try:
            record[key] = json.loads(str(arrays[key]))
        except ValueError as exc:
            raise DataError(f"is not valid JSON ({exc})", path, key) from exc
    actions, lengths, hashes = arrays["actions"], arrays["episode_lengths"], arrays["episode_hashes"]
    if actions.ndim != 2 or actions.dtype != np.float32:
        raise DataError(f"expected a 2-D float32 array, got {actions.dtype} of shape {actions.shape}", path, "actions")
    if not np.isfinite(actions).all():
        raise DataError(f"holds {int((~np.isfinite(actions)).sum())} non-finite values", path, "actions")
    if lengths.ndim != 1 or len(lengths) == 0 or (lengths < 1).any() or int(lengths.sum()) != len(actions):
        raise DataError(f"must be positive and sum to the {len(actions)} actions (got {lengths.size} lengths summing "
                        f"to {int(lengths.sum())})", path, "episode_lengths")  # fmt: skip
    if hashes.shape != lengths.shape:
        raise DataError(f"expected one hash per episode ({len(lengths)}), got {hashes.size}", path, "episode_hashes")
    _replayable(record["metadata"], path)
    record.update(actions=actions, episode_lengths=lengths, episode_hashes=hashes)
    return record


def play_actions(env_name: str, seed: int, env_kwargs: dict[str, Any], actions: np.ndarray, lengths: np.ndarray,
                 bar: Any = None, scaled: bool = False, where: str | os.PathLike | None = None, finish: bool = True,
                 ) -> tuple[list[dict[str, np.ndarray]], dict[str, Any], list[np.ndarray] | None]:  # fmt: skip
    """Step a fresh env (made as a collection makes it, seeded at its first reset) through ``actions``, one episode
    of each length in ``lengths``: the recorded episodes (with ``physics_states`` where the env has them), the
    physics metadata, and each episode's physics states including the one after its last step (None without).
    ``scaled``: the actions are SAC's stored ones, in [-1, 1], which the env got unscaled to its bounds.
    ``finish``: an episode that did not end is marked a timeout, as a collected dataset's last one is (False: the
    episodes as the env ended them, as a checkpoint records them)."""
    env, _, state_recorder = open_env(env_name, seed, env_kwargs)
    try:
        if actions.shape[1:] != env.action_space.shape:
            raise DataError(f"actions of shape {actions.shape[1:]}, but {env_name}'s action space is "
                            f"{env.action_space.shape}", where, "actions")  # fmt: skip
        if scaled:
            low, high = env.action_space.low, env.action_space.high
            actions = low + (0.5 * (actions + 1.0) * (high - low))  # SB3's unscale_action, as SAC acted
        recorder = _Recorder(env)
        row = 0
        for n in lengths:
            recorder.reset()
            for action in actions[row:row + n]:
                recorder.step(action)
            row += int(n)
            if bar is not None:
                bar.update(int(n))
        episodes = recorder.finished_episodes() if finish else \
            [{k: np.asarray(v) for k, v in ep.items()} for ep in recorder.episodes]  # fmt: skip
        physics_meta = _PhysicsStateRecorder.attach_to(state_recorder, episodes)  # reads the open env's model
        states = None if state_recorder is None else [np.stack(ep) for ep in state_recorder.episodes]
    finally:
        env.close()
    return episodes, physics_meta, states


def replay_actions(record: str | os.PathLike | dict[str, Any], out: str | os.PathLike | None = None,
                   force: bool = False, progress: bool = True, verbose: bool = True) -> OfflineDataset:
    """Rebuild the dataset of an action record (a path or ``read_actions``'s dict) by stepping its env; checked
    against the record's episode hashes and fingerprint. With ``out``, the dataset and its card (the collection's,
    with ``replayed_from``) are written there, never over a file without ``force`` (checked before any step)."""
    rec = record if isinstance(record, dict) else read_actions(record)
    meta = rec["metadata"]
    target = None if out is None else _npz(out, force)
    bar = _progress_bar(len(rec["actions"]), f"replay {meta['env']}", progress, unit="step")
    try:
        episodes, physics_meta, _ = play_actions(meta["env"], int(meta["seed"]), dict(meta.get("env_kwargs") or {}),
                                                 rec["actions"], rec["episode_lengths"], bar, where=rec["path"])  # fmt: skip
    finally:
        bar.close()
    dataset = OfflineDataset.from_episodes(episodes, metadata={**meta, **physics_meta})
    got = episode_hashes(dataset)
    differ = np.flatnonzero(got != rec["episode_hashes"])
    if len(differ) or dataset.fingerprint() != rec["fingerprint"]:
        first = f"episode {int(differ[0])} of {len(got)} is the first that differs" if len(differ) else \
            "every episode's hash matches, the fingerprint does not"  # fmt: skip
        raise DataError(f"replaying the actions does not give the recorded dataset ({first}; fingerprint "
                        f"{dataset.fingerprint()} against {rec['fingerprint']}): this env's steps depend on more "
                        "than its state and the action here (another CPU's arithmetic, or another version of the "
                        "env)", rec["path"])  # fmt: skip
    if target is not None:
        dataset.metadata["name"] = target.stem
        dataset.save(target, force=True)
        new_card = dataset_card(dataset)
        with atomic_path(card_path(target)) as tmp:
            card = {**rec["card"], **new_card, "replayed_from": Path(rec["path"]).name}
            tmp.write_text(json.dumps(card, indent=2, default=str) + "\n")
        if verbose:
            print(f"Wrote {target}: {rec['path']} replayed, fingerprint {rec['fingerprint']} matches")
            print(format_card(new_card))
    return dataset
