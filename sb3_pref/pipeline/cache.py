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
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.precision import resolve_precision
from sb3_pref.reward._common import resolve_device
from sb3_pref.utils import DataError, atomic_path, data_root, file_sha256, remove_stale_temps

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
    """``dataset.fingerprint()``: a hash of every row of every array."""
    return dataset.fingerprint()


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
        full["precision"] = resolve_precision(full["precision"], resolve_device(full.get("device", "cpu")))
    return {k: v for k, v in full.items() if k not in KEY_IGNORED}


# ---------------------------------------------------------------------------------------------- entry cards
def write_card(card: Path, files: list[Path], **extra: Any) -> None:
    """Write an entry's card last: the checksums of its files (and ``extra``). The card marks the entry complete."""
    sums = {f.name: file_sha256(f) for f in files if f.exists()}
    with atomic_path(card) as tmp:
        tmp.write_text(json.dumps({**extra, "sha256": sums}, indent=2) + "\n")


def read_card(card: Path, files: list[Path]) -> dict[str, Any] | None:
    """The card of a complete, undamaged entry; None when the entry is missing or half-written (no card, or a file
    missing). A file whose checksum differs from its card's (a damaged entry) warns and gives None: recompute."""
    if not card.exists() or not all(f.exists() for f in files):
        return None
    try:
        meta = json.loads(card.read_text())
    except (OSError, ValueError):
        warnings.warn(f"damaged cache entry {card} (unreadable card); recomputing it", stacklevel=3)
        return None
    sums = meta.get("sha256") if isinstance(meta, dict) else None
    if not isinstance(sums, dict):
        return None  # written before entries had cards: recompute once
    for f in files:
        if sums.get(f.name) != file_sha256(f):
            warnings.warn(f"damaged cache entry: {f} does not match its checksum; recomputing it", stacklevel=3)
            return None
    return meta


def clean_cache(root: str | os.PathLike | None = None) -> None:
    """Remove the temp files a killed run left in the cache and dataset folders."""
    base = cache_dir(root)
    folders = [data_root() / "datasets"] if root is None else []
    if base.is_dir():
        for stage in base.iterdir():
            if stage.is_dir():
                folders.append(stage)
                folders += [entry for entry in stage.iterdir() if entry.is_dir()]
    for folder in folders:
        remove_stale_temps(folder)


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
    card = path.with_suffix(".json")
    if cache:
        meta = read_card(card, [path])
        if meta is not None:
            try:
                return cls.load(path), CacheInfo(key, True, path, meta.get("fit_seconds"))
            except (DataError, OSError, RuntimeError, ValueError, KeyError) as exc:
                warnings.warn(f"damaged cache entry {path} ({exc}); recomputing it", stacklevel=2)
    t0 = time.perf_counter()
    model = cls(**kwargs).fit(preferences)
    info = CacheInfo(key, False, path if cache else None, time.perf_counter() - t0)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)  # the models' save() writes atomically (a temp file renamed into place)
        write_card(card, [path], fit_seconds=info.fit_seconds, n_pairs=len(preferences))
    return model, info
