"""The stage cache: ``$SB3_PREF_DATA/cache/<stage>/<key>``.

A key hashes everything a stage's output depends on: the dataset's arrays, the labels, every constructor argument
of the model or augmenter (defaults filled in, so a default spelled out or left out gives the same key), the
resolved precision, and the source of the package that computes it.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import atomic_path, data_root

# Bump when a stage's cached output format or meaning changes.
CACHE_VERSION = 1
# Constructor arguments that change what is printed, not what is fitted: left out of the keys.
KEY_IGNORED = frozenset({"verbose", "progress", "progress_bar"})


@dataclass
class CacheInfo:
    """Where a stage's output came from: its key, whether the cache held it, its entry, and the fit's time (on a
    hit, the time of the fit that wrote the entry; None when unknown)."""

    key: str | None = None
    hit: bool = False
    path: Path | None = None
    fit_seconds: float | None = None


def fingerprint_dataset(dataset: OfflineDataset) -> str:
    """Hash of the dataset's arrays (ground-truth rewards included: the teacher's labels depend on them)."""
    h = hashlib.sha256()
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode_starts"):
        arr = np.ascontiguousarray(getattr(dataset, name))
        h.update(f"{name}{arr.dtype}{arr.shape}".encode())
        h.update(arr.data)
    return h.hexdigest()[:20]


def fingerprint_preferences(preferences: PreferenceDataset) -> str:
    """Hash of the pair table (indices, lengths, labels and sources)."""
    h = hashlib.sha256()
    for name in ("episode_1", "start_1", "length_1", "episode_2", "start_2", "length_2", "mu"):
        h.update(np.ascontiguousarray(getattr(preferences, name)).data)
    h.update("\x1f".join(map(str, preferences.source)).encode())
    return h.hexdigest()[:20]


def cache_key(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable parts."""
    text = json.dumps([CACHE_VERSION, *parts], sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


_CODE_FINGERPRINTS: dict[str, str] = {}


def code_fingerprint(package: str) -> str:
    """Hash of the source files of a stage's package (e.g. ``sb3_pref.reward``), so that a change to the code that
    produced a cached output invalidates it."""
    if package not in _CODE_FINGERPRINTS:
        import importlib.util

        spec = importlib.util.find_spec(package)
        folders = list(spec.submodule_search_locations or []) if spec is not None else []
        h = hashlib.sha256()
        for folder in folders:
            for path in sorted(Path(folder).rglob("*.py")):
                h.update(path.relative_to(folder).as_posix().encode())
                h.update(path.read_bytes())
        _CODE_FINGERPRINTS[package] = h.hexdigest()[:16]
    return _CODE_FINGERPRINTS[package]


def class_fingerprint(cls: type) -> str:
    """The code a part depends on: its package's source for ours, its own module's source for a user's class."""
    module = cls.__module__
    if module.startswith("sb3_pref."):
        return code_fingerprint(".".join(module.split(".")[:2]))
    try:
        source = inspect.getsource(inspect.getmodule(cls))  # type: ignore[arg-type]
    except (OSError, TypeError):
        source = module
    return hashlib.sha256(source.encode()).hexdigest()[:16]


def cache_dir(root: str | os.PathLike | None = None) -> Path:
    """The stage cache: ``$SB3_PREF_DATA/cache`` unless ``root`` is given."""
    return Path(root) if root is not None else data_root() / "cache"


def canonical_kwargs(cls: Any, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with every other constructor argument of ``cls`` at its default, for a cache key: the same model
    gets the same key whether a default was spelled out (``sb3-pref train``'s YAML lists ``learning_rate`` and
    ``batch_size``) or left out (``sb3-pref augment`` does not)."""
    params = inspect.signature(cls).parameters.values()
    full = {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}
    full.update(kwargs)
    if "precision" in full:  # what runs, not what was asked: "auto" is bf16 on one machine and fp32 on another
        from sb3_pref.precision import resolve_precision
        from sb3_pref.reward._common import resolve_device

        full["precision"] = resolve_precision(full["precision"], resolve_device(full.get("device", "cpu")))
    return {k: v for k, v in full.items() if k not in KEY_IGNORED}


def fit_cached(
    stage: str,
    cls: Any,
    kwargs: dict[str, Any],
    preferences: PreferenceDataset,
    dataset_fp: str,
    cache: bool = True,
    root: str | os.PathLike | None = None,
) -> tuple[Any, CacheInfo]:
    """``cls(**kwargs).fit(preferences)``, or ``cls.load`` of the cache entry ``<stage>/<key>.pt``; the key holds
    every constructor argument of ``cls``. Beside the model, ``<key>.json`` records the fit's time."""
    params = canonical_kwargs(cls, kwargs)
    key = cache_key(stage, dataset_fp, fingerprint_preferences(preferences), params, class_fingerprint(cls))
    path = cache_dir(root) / stage / f"{key}.pt"
    meta_path = path.with_suffix(".json")
    if cache and path.exists():
        try:
            fit_seconds = json.loads(meta_path.read_text()).get("fit_seconds")
        except (OSError, ValueError):
            fit_seconds = None
        return cls.load(path), CacheInfo(key, True, path, fit_seconds)
    t0 = time.perf_counter()
    model = cls(**kwargs).fit(preferences)
    info = CacheInfo(key, False, path if cache else None, time.perf_counter() - t0)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(meta_path) as tmp:  # before the model: the .pt file marks the entry complete
            tmp.write_text(json.dumps({"fit_seconds": info.fit_seconds, "n_pairs": len(preferences)}) + "\n")
        model.save(path)  # the models' save() writes atomically (a temp file renamed into place)
    return model, info
