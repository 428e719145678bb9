"""A SAC collection's checkpoint in portable form, small enough to commit, so that a collection longer than a
machine's life continues on the next machine.

A checkpoint (checkpoint.py) is mostly its replay buffer and recorded episodes: every observation twice, about
700 bytes a step. All of that is what the env gave back for the actions taken, so ``pack`` keeps only SAC's
weights and optimizer states, the counters and RNG states (``weights.pt`` and ``state.json``, as they are), the
replay buffer's actions (16 bytes a step for a 4-D action) and the episode lengths, with a SHA-256 of every array
it leaves out. ``unpack`` steps a fresh env through those actions from the collection's seed, rebuilds the arrays,
checks each against its hash and writes an ordinary checkpoint, which the same command then resumes.

The actions go into chunks that never change (``actions_<from>_<to>.npz``): packing a run again adds a chunk for
the steps since the last one, so a repository that keeps the packed run holds each action once.
``manifest.json``, written last, names the chunks and the files with their SHA-256. No pickle is read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.collect import checkpoint
from sb3_pref.data.collect.replay import play_actions
from sb3_pref.data.dataset import _write_npz
from sb3_pref.utils import DataError, atomic_path, file_sha256

FORMAT = "sb3-pref packed checkpoint 1"
MANIFEST = "manifest.json"
_KEPT = ("state.json", "weights.pt")
_SMALL = ("episode_lengths", "last_obs", "last_episode_starts")  # kept as they are, in small.npz


def _array_sha(a: np.ndarray) -> str:
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(np.ascontiguousarray(a).data)
    return h.hexdigest()


def _chunks(out: Path, manifest: dict[str, Any] | None, actions: np.ndarray) -> list[dict[str, Any]]:
    """The chunks of an earlier pack that hold this run's first actions (checked), and one for the rest."""
    kept: list[dict[str, Any]] = []
    end = 0
    for chunk in (manifest or {}).get("action_chunks", []):
        start, stop = int(chunk["start"]), int(chunk["stop"])
        with np.load(out / chunk["file"], allow_pickle=False) as npz:
            same = start == end and stop <= len(actions) and np.array_equal(npz["actions"], actions[start:stop])
        if not same:
            raise DataError(f"{chunk['file']} is not this run's actions {start}-{stop}: the folder holds another "
                            "run; pack into an empty folder or pass --force", out)  # fmt: skip
        kept.append(chunk)
        end = stop
    if end < len(actions):
        name = f"actions_{end}_{len(actions)}.npz"
        with atomic_path(out / name) as tmp:
            _write_npz(tmp, {"actions": actions[end:]})
        kept.append({"file": name, "start": end, "stop": len(actions), "sha256": file_sha256(out / name)})
    return kept


def pack(folder: str | os.PathLike, out: str | os.PathLike, force: bool = False) -> Path:
    """Pack the latest checkpoint of the collection in ``folder`` (its ``--checkpoint-dir``) into ``out``; returns
    ``out``. A folder that holds a pack of another run is refused without ``force``."""
    folder, out = Path(folder), Path(out)
    info = checkpoint.read_pointer(folder)
    if info is None:
        raise DataError(f"no checkpoint ({checkpoint.LATEST} missing)", folder, "checkpoint_dir")
    ckpt = checkpoint.latest(folder, info["settings"])
    with np.load(ckpt / "arrays.npz", allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    earlier = None
    if (out / MANIFEST).is_file() and not force:
        earlier = read_manifest(out)
        if earlier["settings"] != info["settings"]:
            raise DataError("holds a pack of another collection; pack into an empty folder or pass --force", out)
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    actions = np.ascontiguousarray(arrays["rb_actions"])
    chunks = _chunks(out, earlier, actions)
    with atomic_path(out / "small.npz") as tmp:
        _write_npz(tmp, {k: arrays[k] for k in _SMALL})
    for name in _KEPT:
        with atomic_path(out / name) as tmp:
            shutil.copyfile(ckpt / name, tmp)
    manifest = {
        "format": FORMAT, "step": info["step"], "settings": info["settings"],
        "action_chunks": chunks,
        "arrays": {k: {"dtype": v.dtype.str, "shape": list(v.shape), "sha256": _array_sha(v)} for k, v in arrays.items()},
        "files": {name: file_sha256(out / name) for name in (*_KEPT, "small.npz")},
    }  # fmt: skip
    with atomic_path(out / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    for stale in out.glob("actions_*.npz"):  # a chunk of an interrupted pack that the manifest does not name
        if stale.name not in {c["file"] for c in chunks}:
            stale.unlink()
    return out


def read_manifest(packed: str | os.PathLike) -> dict[str, Any]:
    """A pack's manifest, with every file it names checked against its SHA-256."""
    packed = Path(packed)
    path = packed / MANIFEST
    if not path.is_file():
        raise DataError(f"no {MANIFEST} (not a packed checkpoint)", packed)
    try:
        manifest = json.loads(path.read_text())
        files = {**manifest["files"], **{c["file"]: c["sha256"] for c in manifest["action_chunks"]}}
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"unreadable manifest ({type(exc).__name__}: {exc})", path) from exc
    if manifest.get("format") != FORMAT:
        raise DataError(f"format {manifest.get('format')!r}; this version reads {FORMAT!r}", path, "format")
    for name, digest in files.items():
        if not (packed / name).is_file() or file_sha256(packed / name) != digest:
            raise DataError(f"{name} is missing or changed (SHA-256 mismatch)", packed)
    return manifest


def unpack(packed: str | os.PathLike, folder: str | os.PathLike, force: bool = False) -> Path:
    """Rebuild the checkpoint packed in ``packed`` into ``folder`` (the collection's ``--checkpoint-dir``) by
    stepping its env through the recorded actions; returns the checkpoint's directory. Every rebuilt array must
    hash as the packed run's did, else nothing is written. A folder that holds a checkpoint is left alone without
    ``force``."""
    packed, folder = Path(packed), Path(folder)
    manifest = read_manifest(packed)
    if checkpoint.read_pointer(folder) is not None and not force:
        raise DataError("already holds a checkpoint; pass --force to replace it", folder, "checkpoint_dir")
    with np.load(packed / "small.npz", allow_pickle=False) as npz:
        small = {k: npz[k] for k in _SMALL}
    parts = []
    for chunk in manifest["action_chunks"]:
        with np.load(packed / chunk["file"], allow_pickle=False) as npz:
            parts.append(npz["actions"])
    rb_actions = np.concatenate(parts)
    arrays = _replay(manifest, rb_actions, small)
    for name, want in manifest["arrays"].items():
        got = arrays.get(name)
        if got is None or _array_sha(got) != want["sha256"]:
            raise DataError(f"the rebuilt {name} differs from the packed run's: this env's steps depend on more than "
                            "its state and the action here (another CPU's arithmetic, or another version of the env)",
                            packed)  # fmt: skip
    step = int(manifest["step"])
    tmp = folder / f"ckpt_{step}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    np.savez(tmp / "arrays.npz", **{k: arrays[k] for k in manifest["arrays"]})
    for name in _KEPT:
        shutil.copyfile(packed / name, tmp / name)
    return checkpoint.publish(folder, tmp, step, manifest["settings"])


def _replay(manifest: dict[str, Any], rb_actions: np.ndarray, small: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The checkpoint's arrays, rebuilt: its finished episodes replayed from the seed, and the replay buffer that
    SB3 filled from them (``rb_*``: the episodes' rows, one env, with SAC's stored actions)."""
    settings = manifest["settings"]
    lengths = small["episode_lengths"]
    if int(lengths.sum()) != len(rb_actions):
        raise DataError(f"episode lengths sum to {int(lengths.sum())}, the actions are {len(rb_actions)}", MANIFEST)
    episodes, _, physics = play_actions(settings["env"], int(settings["seed"]), dict(settings.get("env_kwargs") or {}),
                                        rb_actions[:, 0], lengths, scaled=True, finish=False)  # fmt: skip
    arrays = checkpoint._stack_episodes(episodes)
    spec = manifest["arrays"]

    def column(name: str, values: np.ndarray) -> np.ndarray:
        return values.astype(np.dtype(spec[name]["dtype"])).reshape(spec[name]["shape"])

    arrays.update(
        rb_observations=column("rb_observations", arrays["ep_observations"]),
        rb_next_observations=column("rb_next_observations", arrays["ep_next_observations"]),
        rb_actions=rb_actions,
        rb_rewards=column("rb_rewards", arrays["ep_rewards"]),
        rb_dones=column("rb_dones", arrays["ep_terminals"] | arrays["ep_timeouts"]),
        rb_timeouts=column("rb_timeouts", arrays["ep_timeouts"]),
        **small,
    )
    if physics is not None:
        arrays["physics_lengths"] = np.array([len(s) for s in physics], dtype=np.int64)
        arrays["physics_states"] = np.concatenate(physics) if physics else np.zeros(0)
    return arrays
