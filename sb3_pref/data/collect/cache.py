"""The dataset cache: ``<data_root>/datasets/<env>/<source>-e<episodes>-s<seed>.npz`` and its dataset card
(``.card.json``)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import canonical_name
from sb3_pref.utils import atomic_path, data_root


# ---------------------------------------------------------------------------------------------- cache and card
def dataset_path(
    env_name: str, source: str, n_episodes: int | None, n_steps: int | None, seed: int, extra: dict[str, Any] | None = None
) -> Path:
    """Cache location: ``<data_root>/datasets/<env>/<source>-e<N>|n<steps>-s<seed>[-<hash of extra>].npz``."""
    size = f"e{n_episodes}" if n_episodes is not None else f"n{n_steps}"
    stem = f"{source}-{size}-s{seed}"
    if extra:
        digest = hashlib.sha1(json.dumps(extra, sort_keys=True, default=str).encode()).hexdigest()[:8]
        stem += f"-{digest}"
    return data_root() / "datasets" / canonical_name(env_name) / f"{stem}.npz"

def card_path(npz_path: str | os.PathLike) -> Path:
    p = Path(npz_path)
    return p.with_name(p.name[: -len(".npz")] + ".card.json" if p.name.endswith(".npz") else p.name + ".card.json")

def dataset_card(dataset: OfflineDataset) -> dict[str, Any]:
    """The card: ``OfflineDataset.summary()`` plus the collection metadata (without per-episode lists)."""
    meta = {k: v for k, v in dataset.metadata.items() if k != "params"}
    params = dict(dataset.metadata.get("params", {}))
    params.pop("quality", None)
    return {**dataset.summary(), **meta, "params": params}

def write_card(dataset: OfflineDataset, npz_path: str | os.PathLike, **extra: Any) -> Path:
    """The dataset's card (``<name>.json`` beside the ``.npz``): its summary, plus ``extra`` (e.g. the collection
    time, which stays out of the ``.npz`` so that the same seed gives the same bytes)."""
    path = card_path(npz_path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**dataset_card(dataset), **extra}, indent=2, default=str) + "\n")
    return path

def format_card(card: dict[str, Any]) -> str:
    r = card["return"]
    return (
        f"{card.get('env')} [{card.get('source')}, seed {card.get('seed')}]: {card['episodes']} episodes, "
        f"{card['transitions']} transitions, return min/median/max {r['min']:.1f}/{r['median']:.1f}/{r['max']:.1f}, "
        f"success fraction {card['success_fraction']:.3f}"
    )


def load_existing(path: Path, what: str, verbose: bool) -> OfflineDataset:
    """The dataset already at ``path``; with ``verbose``, ``Loaded <what> <path>`` and its card."""
    dataset = OfflineDataset.load(path)
    if verbose:
        print(f"Loaded {what} {path}")
        print(format_card(dataset_card(dataset)))
    return dataset
