"""Which segment pairs to show: uniform random pairs, or those a score ensemble is least sure about."""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.utils import DataError

SELECT_METHODS = ("random", "disagreement")
ENUMERATE_MAX_PAIRS = 1_000_000  # when random draws cannot find enough pairs, list them all if there are at most this many


def count_segments(dataset: OfflineDataset, segment_length: int, split: str = "train") -> int:
    """How many windows of ``segment_length`` steps fit in the episodes of ``split``."""
    eps = dataset.split_episodes(split)
    return int(np.maximum(dataset.episode_lengths[eps] - int(segment_length) + 1, 0).sum())


def count_pairs(dataset: OfflineDataset, segment_length: int, split: str = "train") -> int:
    """How many distinct pairs (either order, never a segment with itself) of such windows there are."""
    s = count_segments(dataset, segment_length, split)
    return s * (s - 1) // 2


def pair_keys(dataset: OfflineDataset, pairs: np.ndarray) -> np.ndarray:
    """One int64 per pair, the same for (a, b) and (b, a): both orders are the same question."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 4)
    g1 = dataset.episode_starts[pairs[:, 0]] + pairs[:, 1]
    g2 = dataset.episode_starts[pairs[:, 2]] + pairs[:, 3]
    return np.minimum(g1, g2) * len(dataset) + np.maximum(g1, g2)


def random_pairs(
    dataset: OfflineDataset,
    n: int,
    segment_length: int = 25,
    split: str = "train",
    rng: np.random.Generator | int | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """``n`` distinct uniform random pairs ``(episode_1, start_1, episode_2, start_2)`` (the paper's labeled set).

    Pairs in ``exclude`` (either order) and pairs of a segment with itself are never returned.
    """
    rng = np.random.default_rng(rng)
    seen = pair_keys(dataset, exclude) if exclude is not None else np.zeros(0, dtype=np.int64)
    out = np.zeros((0, 4), dtype=np.int64)
    for _ in range(20):
        m = max(2 * (n - len(out)), 16)
        ep, st = dataset.sample_segments(2 * m, segment_length, split, rng)
        cand = np.stack([ep[:m], st[:m], ep[m:], st[m:]], axis=1)
        keys = pair_keys(dataset, cand)
        _, first = np.unique(keys, return_index=True)
        keep = np.zeros(m, dtype=bool)
        keep[first] = True  # first occurrence of each key, in draw order
        keep &= ~np.all(cand[:, :2] == cand[:, 2:], axis=1) & ~np.isin(keys, seen)
        out = np.concatenate([out, cand[keep]], axis=0)
        seen = np.concatenate([seen, keys[keep]])
        if len(out) >= n:
            return out[:n]
    if count_pairs(dataset, segment_length, split) <= ENUMERATE_MAX_PAIRS:  # few pairs left: list them all
        ep, st = dataset.valid_starts(segment_length, split)
        i, j = np.triu_indices(len(ep), k=1)
        cand = np.stack([ep[i], st[i], ep[j], st[j]], axis=1).astype(np.int64)
        cand = cand[~np.isin(pair_keys(dataset, cand), seen)]
        cand = cand[rng.permutation(len(cand))[: n - len(out)]]
        out = np.concatenate([out, cand], axis=0)
        if len(out) >= n:
            return out[:n]
    raise DataError(f"the {split!r} split has fewer than {n} distinct unlabeled pairs of {segment_length} steps", field="n")


def pair_disagreement(dataset: OfflineDataset, pairs: np.ndarray, score_model: Any, segment_length: int = 25) -> np.ndarray:
    """Std across ensemble members of P(second preferred) = sigmoid(R2 - R1), one value per pair."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 4)
    idx1 = dataset.segment_indices(pairs[:, 0], pairs[:, 1], segment_length)
    idx2 = dataset.segment_indices(pairs[:, 2], pairs[:, 3], segment_length)
    rows = np.concatenate([idx1, idx2], axis=0).reshape(-1)
    r = np.asarray(score_model.predict_members(dataset.observations[rows], dataset.actions[rows]), dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != rows.size:
        raise DataError(f"predict_members returned shape {r.shape}, expected (n_members, {rows.size})", field="score_model")
    ret = r.reshape(r.shape[0], 2, len(pairs), segment_length).sum(axis=3)  # (E, 2, P)
    p = 1.0 / (1.0 + np.exp(-(ret[:, 1] - ret[:, 0])))
    return p.std(axis=0)


def select_pairs(
    dataset: OfflineDataset,
    n: int,
    method: str = "random",
    segment_length: int = 25,
    split: str = "train",
    seed: int | None = 0,
    score_model: Any = None,
    n_candidates: int | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """``n`` pairs to label, in the order to show them, as rows ``(episode_1, start_1, episode_2, start_2)``.

    ``random`` draws uniform random pairs. ``disagreement`` draws ``n_candidates`` (default ``max(10 n, 1000)``)
    random pairs and keeps the ``n`` with the highest ensemble disagreement (see ``pair_disagreement``), most
    uncertain first.
    """
    if method not in SELECT_METHODS:
        raise DataError(f"unknown selection {method!r}; expected one of {SELECT_METHODS}", field="select")
    if n <= 0:
        raise DataError(f"must be positive, got {n}", field="n")
    rng = np.random.default_rng(seed)
    if method == "random":
        return random_pairs(dataset, n, segment_length, split, rng, exclude)
    if score_model is None:
        raise DataError("--select disagreement needs a score ensemble (--score-model PATH)", field="score_model")
    m = max(n, n_candidates if n_candidates is not None else max(10 * n, 1000))
    try:
        cand = random_pairs(dataset, m, segment_length, split, rng, exclude)
    except DataError:
        cand = random_pairs(dataset, n, segment_length, split, rng, exclude)
    d = pair_disagreement(dataset, cand, score_model, segment_length)
    order = np.argsort(-d, kind="stable")[:n]
    return cand[order]
