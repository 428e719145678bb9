"""Diagnostics of augmented feedback (the paper's Tables 8, 10, 12 and Figures 2, 6, 7).

- ``agreement``: how often augmented labels agree with the ground truth (Table 10).
- ``kl_to_random``: KL(P_aug || P_random) between 2-D histograms of the pairs' (lower, higher) GT segment
  returns and the histogram of uniformly random pairs of the same candidate pool (Table 8, Fig. 3).
- ``save_heatmap``: P_aug / P_random as a PNG (Fig. 6).
- ``inter_bucket_accuracy``: GT ordering accuracy between CUDA's buckets (Fig. 7a); ``save_bucket_accuracy``
  draws it (and, beside it, the same matrix for the augmented pairs alone) as a PNG.
- ``reward_correlation``: Pearson correlation of a learned per-step reward with the GT reward (Table 12).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.reward.relabel import pearson
from sb3_pref.utils import DataError, atomic_path

__all__ = [
    "agreement",
    "diagnose",
    "inter_bucket_accuracy",
    "kl_to_random",
    "pair_histogram",
    "random_pair_histogram",
    "reward_correlation",
    "save_bucket_accuracy",
    "save_heatmap",
]

KL_EPS = 1e-6


def _pair_returns(pairs: PreferenceDataset, dataset: OfflineDataset | None) -> tuple[np.ndarray, np.ndarray, OfflineDataset]:
    ds = pairs.require_dataset(dataset, arg="pairs")
    r1 = ds.segment_returns(pairs.episode_1, pairs.start_1, pairs.segment_length) if len(pairs) else np.zeros(0)
    r2 = ds.segment_returns(pairs.episode_2, pairs.start_2, pairs.segment_length) if len(pairs) else np.zeros(0)
    return r1.astype(np.float64), r2.astype(np.float64), ds


def agreement(pairs: PreferenceDataset, dataset: OfflineDataset | None = None, teacher: Any = None) -> dict[str, float]:
    """Agreement of labels with the ground truth.

    ``agreement``: over hard labels (mu != 0.5), the fraction whose preferred side has the larger GT segment
    return (equal returns count 1/2); NaN if no label is hard. With ``teacher`` (e.g. ``ScriptedTeacher``, which
    calls small differences ties): ``agreement_teacher`` over pairs both call hard, ``teacher_tie_rate`` (hard
    labels the teacher calls a tie) and ``tie_agreement`` (labeled ties the teacher also calls a tie).
    """
    r1, r2, ds = _pair_returns(pairs, dataset)
    mu = pairs.mu.astype(np.float64)
    hard = mu != 0.5
    second = mu > 0.5
    score = np.where(r2 > r1, second, np.where(r2 < r1, ~second, 0.5)).astype(np.float64)
    out: dict[str, float] = {
        "n_pairs": float(len(pairs)),
        "n_hard": float(hard.sum()),
        "n_ties": float((~hard).sum()),
        "agreement": float(score[hard].mean()) if hard.any() else float("nan"),
    }
    if teacher is not None and len(pairs):
        from sklearn.base import clone

        t = clone(teacher)  # a fresh copy: diagnostics must not count against the teacher's query budget
        t_mu = np.asarray(
            t.compare(ds, pairs.episode_1, pairs.start_1, pairs.episode_2, pairs.start_2, segment_length=pairs.segment_length),
            dtype=np.float64,
        )
        t_hard = np.isfinite(t_mu) & (t_mu != 0.5)
        both = hard & t_hard
        out["agreement_teacher"] = float(((t_mu[both] > 0.5) == second[both]).mean()) if both.any() else float("nan")
        out["teacher_tie_rate"] = float((hard & (t_mu == 0.5)).sum() / max(hard.sum(), 1))
        out["tie_agreement"] = float((~hard & (t_mu == 0.5)).sum() / (~hard).sum()) if (~hard).any() else float("nan")
    return out


def _bin(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin index of each value; values outside the edges go to the first or last bin."""
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)


def pair_histogram(r_a: np.ndarray, r_b: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Counts of pairs by (bin of the lower return, bin of the higher return); upper triangle, shape (B, B)."""
    b = len(edges) - 1
    lo, hi = _bin(np.minimum(r_a, r_b), edges), _bin(np.maximum(r_a, r_b), edges)
    return np.bincount(lo * b + hi, minlength=b * b).reshape(b, b).astype(np.float64)


def random_pair_histogram(pool_returns: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Exact expected counts of ``pair_histogram`` over all unordered pairs of distinct pool segments."""
    b = len(edges) - 1
    h = np.bincount(_bin(np.asarray(pool_returns, np.float64), edges), minlength=b).astype(np.float64)
    out = np.triu(np.outer(h, h), 1)
    out[np.diag_indices(b)] = h * (h - 1) / 2
    return out


def kl_to_random(
    pairs: PreferenceDataset,
    pool_returns: np.ndarray,
    dataset: OfflineDataset | None = None,
    bins: int = 25,
    eps: float = KL_EPS,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """KL(P_aug || P_random) over the ``bins`` x ``bins`` (lower, higher) GT-return histogram.

    Bins span the pool's GT return range; P_random is exact (all pairs of the pool). Both are smoothed over the
    B(B+1)/2 cells a pair can fall in: P = (counts / total + eps) / (1 + eps * cells). Returns
    ``(kl, P_aug, P_random, edges)``.
    """
    pool = np.asarray(pool_returns, dtype=np.float64)
    if len(pool) < 2:
        raise DataError(f"the candidate pool holds {len(pool)} segments; KL needs at least 2", field="pool_returns")
    if len(pairs) == 0:
        raise DataError("no augmented pairs: KL to random is undefined", field="pairs")
    r1, r2, _ = _pair_returns(pairs, dataset)
    lo, hi = float(pool.min()), float(pool.max())
    if hi <= lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    support = np.triu(np.ones((bins, bins), dtype=bool))
    n_cells = int(support.sum())

    def smooth(h: np.ndarray) -> np.ndarray:
        p = np.where(support, h / h.sum() + eps, 0.0)
        return p / (1.0 + eps * n_cells)

    p_aug = smooth(pair_histogram(r1, r2, edges))
    p_rand = smooth(random_pair_histogram(pool, edges))
    kl = float(np.sum(p_aug[support] * np.log(p_aug[support] / p_rand[support])))
    return kl, p_aug, p_rand, edges


def save_heatmap(
    p_aug: np.ndarray, p_rand: np.ndarray, edges: np.ndarray, path: str | os.PathLike, title: str = "", force: bool = True
) -> Path:
    """PNG of P_aug / P_random (x: lower GT return, y: higher), ratio 1 = as random sampling; written atomically.

    The colour scale spans [0, 2] around 1 (larger ratios saturate), as the paper's Fig. 6 does around 1.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(p_rand > 0, p_aug / p_rand, np.nan)
    path = Path(path)
    fig, ax = plt.subplots(figsize=(5, 4.2))
    try:
        im = ax.imshow(
            ratio.T, origin="lower", extent=(edges[0], edges[-1], edges[0], edges[-1]), cmap="coolwarm",
            vmin=0.0, vmax=2.0, aspect="auto",
        )
        fig.colorbar(im, ax=ax, label="P_aug / P_random")
        ax.set_xlabel("GT return of the lower segment")
        ax.set_ylabel("GT return of the higher segment")
        ax.set_title(title)
        fig.tight_layout()
        with atomic_path(path, force=force) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
    finally:
        plt.close(fig)
    return path


def save_bucket_accuracy(
    acc: np.ndarray,
    path: str | os.PathLike,
    title: str = "",
    pair_acc: np.ndarray | None = None,
    pair_counts: np.ndarray | None = None,
    force: bool = True,
) -> Path:
    """PNG of a (K, K) inter-bucket accuracy matrix (``inter_bucket_accuracy``), cell (i, j) for buckets i < j
    (row: the lower bucket, column: the higher one), colour from 0.5 (chance) to 1; written atomically.

    With ``pair_acc`` (K, K), a second panel beside it: the GT agreement of the augmented pairs per bucket pair
    (NaN where none were drawn), with ``pair_counts`` (K, K) the number of pairs, printed in the cells when K <= 13.
    Values are printed in the cells when K <= 17. Needs K >= 2.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(np.asarray(acc, dtype=np.float64), "all cross-bucket pairs")]
    if pair_acc is not None:
        label = "augmented pairs (after the filter)" + (": agreement, count" if pair_counts is not None else "")
        panels.append((np.asarray(pair_acc, dtype=np.float64), label))
    k = panels[0][0].shape[0]
    if k < 2 or any(m.shape != (k, k) for m, _ in panels):
        raise ValueError(f"save_bucket_accuracy needs (K, K) matrices with K >= 2, got {[m.shape for m, _ in panels]}")
    # rows i = 0..K-2, columns j = 1..K-1: the cells i < j, nothing else
    upper = np.triu(np.ones((k - 1, k - 1), dtype=bool))
    path = Path(path)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + 1.0, 4.2), squeeze=False, layout="constrained")
    try:
        im = None
        for n, (ax, (matrix, label)) in enumerate(zip(axes[0], panels, strict=True)):
            shown = np.where(upper, matrix[:-1, 1:], np.nan)
            im = ax.imshow(shown, origin="upper", cmap="viridis", vmin=0.5, vmax=1.0, interpolation="nearest")
            if k <= 17:
                size = 7 if k <= 11 else 5
                for i, j in zip(*np.nonzero(upper & np.isfinite(shown)), strict=True):
                    text = f"{shown[i, j]:.2f}"
                    if n == 1 and pair_counts is not None and k <= 13:
                        text += f"\n{int(pair_counts[i, j + 1])}"
                    colour = "black" if shown[i, j] > 0.8 else "white"
                    ax.text(j, i, text, ha="center", va="center", fontsize=size, color=colour)
            ticks = np.arange(k - 1) if k <= 21 else np.arange(0, k - 1, max(1, k // 10))
            ax.set_xticks(ticks, [str(t + 1) for t in ticks])
            ax.set_yticks(ticks, [str(t) for t in ticks])
            ax.tick_params(labelsize=7)
            ax.set_xlabel("bucket j (higher predicted return)")
            ax.set_ylabel("bucket i (lower)")
            ax.set_title(label, fontsize=9)
        fig.colorbar(im, ax=list(axes[0]), label="fraction ordered as the buckets (GT)", shrink=0.8)
        if title:
            fig.suptitle(title, fontsize=10)
        with atomic_path(path, force=force) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
    finally:
        plt.close(fig)
    return path


def inter_bucket_accuracy(gt_returns: np.ndarray, buckets: np.ndarray, n_buckets: int | None = None) -> np.ndarray:
    """(K, K) matrix: for buckets i != j, the fraction of all pairs (a in B_i, b in B_j) whose GT order agrees with
    the bucket order (equal GT returns count 1/2); symmetric, NaN on the diagonal and for empty buckets."""
    gt = np.asarray(gt_returns, dtype=np.float64)
    buckets = np.asarray(buckets, dtype=np.int64)
    k = int(buckets.max()) + 1 if n_buckets is None else int(n_buckets)
    sizes = np.bincount(buckets, minlength=k).astype(np.float64)
    acc = np.full((k, k), np.nan)
    for i in range(k):  # K searchsorted passes over all candidates
        v = np.sort(gt[buckets == i])
        if not len(v):
            continue
        left = np.searchsorted(v, gt, side="left")
        right = np.searchsorted(v, gt, side="right")
        # for every candidate x: pairs (a in B_i, x) with GT_a < GT_x, ties half
        wins = np.bincount(buckets, weights=left + 0.5 * (right - left), minlength=k)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = wins / (sizes[i] * sizes)
        for j in range(i + 1, k):
            acc[i, j] = acc[j, i] = frac[j]
    return acc


def reward_correlation(
    model: Any, dataset: OfflineDataset, max_rows: int | None = 200_000, random_state: int | None = 0
) -> float:
    """Pearson correlation between ``model``'s per-step reward and the GT reward on a random subset of rows:
    ``sb3_pref.reward.relabel.pearson(dataset, model, max_rows=max_rows, random_state=random_state)``."""
    return pearson(dataset, model, max_rows=max_rows, random_state=random_state)


def diagnose(
    augmenter: Any,
    dataset: OfflineDataset | None = None,
    teacher: Any = None,
    bins: int = 25,
    heatmap_path: str | os.PathLike | None = None,
    force: bool = True,
) -> dict[str, Any]:
    """Everything above for a fitted augmenter: counts, agreement, KL to random, k, shortfall, timing."""
    pairs: PreferenceDataset = augmenter.pairs_
    ds = dataset if dataset is not None else pairs.dataset
    out: dict[str, Any] = {"method": getattr(augmenter, "name", type(augmenter).__name__), "n_pairs": len(pairs)}
    out.update({k: v for k, v in agreement(pairs, ds, teacher).items() if k != "n_pairs"})
    if hasattr(augmenter, "candidates_"):
        ep, st = augmenter.candidates_
        length = augmenter.segment_length
    elif len(pairs):  # ranking methods: the pool is the ranked segments
        keys = np.unique(pairs.segment_keys(), axis=0)
        ep, st, length = keys[:, 0], keys[:, 1], pairs.segment_length
    else:
        ep = st = np.empty(0, dtype=np.int64)
        length = getattr(augmenter, "segment_length", 25)
    out["n_candidates"] = len(ep)
    if len(pairs) and len(ep) >= 2:
        assert ds is not None
        pool = ds.segment_returns(ep, st, length)
        kl, p_aug, p_rand, edges = kl_to_random(pairs, pool, ds, bins=bins)
        out["kl"] = kl
        if heatmap_path is not None:
            save_heatmap(p_aug, p_rand, edges, heatmap_path, title=f"{out['method']}: P_aug / P_random", force=force)
            out["heatmap"] = os.fspath(heatmap_path)
        if hasattr(augmenter, "buckets_"):
            acc = inter_bucket_accuracy(pool, augmenter.buckets_, augmenter.k_)
            out["inter_bucket_accuracy"] = np.where(np.isnan(acc), None, np.round(acc, 4)).tolist()
    else:
        out["kl"] = float("nan")
    for name in ("k_", "n_queries_used_", "n_ranked_", "n_drawn_", "acceptance_rate_", "n_cyclic_"):
        if hasattr(augmenter, name):
            value = getattr(augmenter, name)
            out[name.rstrip("_")] = value.item() if hasattr(value, "item") else value
    if hasattr(augmenter, "silhouette_"):
        out["silhouette"] = {str(k): round(float(v), 6) for k, v in augmenter.silhouette_.items()}
    if hasattr(augmenter, "shortfall_"):
        sf = np.asarray(augmenter.shortfall_)
        out["shortfall"] = int(sf.sum())
    out["seconds"] = float(getattr(augmenter, "seconds_", float("nan")))
    if hasattr(augmenter, "timings_"):
        out["timings"] = {k: round(float(v), 4) for k, v in augmenter.timings_.items()}
    return out
