"""Relabel every transition of an ``OfflineDataset`` with a learned reward, and score it against the ground truth."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.utils import DataError

NORMALIZE = (None, "minmax")


def relabel(dataset: OfflineDataset, model: Any, normalize: str | None = None, batch_size: int = 65536) -> np.ndarray:
    """A learned per-step reward for every transition, shape (N,), float32.

    ``model`` is anything with ``predict(obs, actions) -> (N,)`` (a ``RewardEnsemble`` gives its ensemble mean);
    a model with ``predict_dataset(dataset)`` (``PTReward``: left-padded causal windows per episode) uses that.
    ``normalize=None`` keeps the model's scale (the CUDA authors' setting: [0, 2] for the linear form);
    ``"minmax"`` rescales to [0, 1] over the dataset, as LiRE does (a constant reward becomes all zeros).
    """
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be None or 'minmax', got {normalize!r}")
    if not isinstance(dataset, OfflineDataset):
        raise TypeError(f"relabel: dataset must be an OfflineDataset, got {type(dataset).__name__}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if hasattr(model, "predict_dataset"):
        rewards = _checked(np.asarray(model.predict_dataset(dataset), dtype=np.float32), len(dataset))
    else:
        rewards = _predict_rows(model, dataset.observations, dataset.actions, batch_size)
    if normalize == "minmax":
        lo, hi = float(rewards.min()), float(rewards.max())
        if hi - lo <= 0:
            warnings.warn("relabel: the learned reward is constant; minmax gives all zeros", UserWarning, stacklevel=2)
            return np.zeros_like(rewards)
        rewards = ((rewards - lo) / (hi - lo)).astype(np.float32)
    return rewards


def _predict_rows(model: Any, observations: np.ndarray, actions: np.ndarray, batch_size: int) -> np.ndarray:
    """``model.predict`` over the rows in batches of ``batch_size``: (N,) float32, checked."""
    if not hasattr(model, "predict"):
        raise TypeError(
            f"relabel: model must have predict(obs, actions) or predict_dataset(dataset); got {type(model).__name__}"
        )
    parts = [
        np.asarray(model.predict(observations[lo : lo + batch_size], actions[lo : lo + batch_size]))
        for lo in range(0, len(observations), batch_size)
    ]
    return _checked(np.concatenate(parts).astype(np.float32).reshape(-1), len(observations))


def _checked(rewards: np.ndarray, n: int) -> np.ndarray:
    if rewards.shape != (n,):
        raise DataError(f"the model returned shape {rewards.shape}, expected ({n},)", field="rewards")
    if not np.all(np.isfinite(rewards)):
        raise DataError(f"the model returned NaN or inf at row {int(np.argmax(~np.isfinite(rewards)))}", field="rewards")
    return rewards


def pearson(
    dataset: OfflineDataset,
    model: Any,
    split: str = "all",
    max_rows: int | None = None,
    random_state: int | None = 0,
) -> float:
    """Pearson correlation of the learned per-step reward with the ground-truth reward over the rows of the
    episodes of ``split`` (a diagnostic, as in the paper's Table 12); NaN when either is constant.

    With ``max_rows``, only a random subset of that many of those rows (drawn with ``random_state``) is
    scored: a model with ``predict(obs, actions)`` then predicts those rows only. A model with
    ``predict_dataset`` (``PTReward``) always scores the whole dataset, as ``relabel`` does.
    """
    eps = dataset.split_episodes(split)
    rows = np.concatenate([np.arange(dataset.episode_starts[e], dataset.episode_starts[e + 1]) for e in eps])
    subset = max_rows is not None and rows.size > max_rows
    if subset:
        rows = rows[np.sort(np.random.default_rng(random_state).choice(rows.size, size=max_rows, replace=False))]
    if subset and not hasattr(model, "predict_dataset"):
        learned = _predict_rows(model, dataset.observations[rows], dataset.actions[rows], batch_size=rows.size)
    else:
        learned = relabel(dataset, model)[rows]
    return correlation(learned, dataset.rewards[rows])


def correlation(learned: np.ndarray, truth: np.ndarray) -> float:
    """Pearson correlation of two per-step rewards (``pearson``'s measure on rewards already computed, e.g.
    ``relabel``'s); NaN when either is constant."""
    learned, truth = np.asarray(learned, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if learned.std() == 0 or truth.std() == 0:
        return float("nan")
    return float(np.corrcoef(learned, truth)[0, 1])
