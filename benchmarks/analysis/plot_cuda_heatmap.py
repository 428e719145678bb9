"""Draw docs/figures/cuda_heatmap.png and docs/figures/bucket_accuracy.png: CUDA on a small dataset with fixed seeds.

    python benchmarks/analysis/plot_cuda_heatmap.py                      # point-reach, about a minute on one CPU thread
    python benchmarks/analysis/plot_cuda_heatmap.py --dataset box-close.npz --segment-length 25 --out /tmp/fig  # a MetaWorld file

Steps (every seed fixed, so a rerun draws the same figures on the same machine):

1. the dataset: ``make_point_dataset(300, seed=0)`` of point-reach without termination on success (every episode is
   50 steps, so every window of ``--segment-length`` steps is a candidate), or an ``OfflineDataset`` ``.npz``;
2. ``--n-feedback`` scripted-teacher pairs (seed 0) and a 7 x MR-exp score ensemble (``random_state=0``);
3. ``CUDAAugmenter(n_pairs, n_candidates, z=3.1, k_max=20, random_state=0)``;
4. ``cuda_heatmap.png``: P_aug / P_random over the (lower, higher) GT segment returns of the pairs
   (``kl_to_random`` + ``save_heatmap``, the paper's Fig. 6); ``bucket_accuracy.png``: the inter-bucket GT accuracy
   of all cross-bucket pairs of candidates (``inter_bucket_accuracy``, Fig. 7a) beside the GT agreement of the
   augmented pairs per bucket pair (what the filter R_a + z u_a < R_b - z u_b keeps).

The numbers behind the figures (k, agreement, KL, the matrices) are printed and written to ``<out>/cuda_figures.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def bucket_pair_agreement(
    gt: np.ndarray, buckets: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """(K, K) GT agreement of the augmented pairs (lo worse, hi preferred) per (bucket of lo, bucket of hi), equal GT
    returns counting 1/2 (NaN where no pair was drawn), and the number of pairs per cell."""
    score = np.where(gt[hi] > gt[lo], 1.0, np.where(gt[hi] < gt[lo], 0.0, 0.5))
    cell = buckets[lo] * k + buckets[hi]
    counts = np.bincount(cell, minlength=k * k).reshape(k, k)
    sums = np.bincount(cell, weights=score, minlength=k * k).reshape(k, k)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan), counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", help="an OfflineDataset .npz (e.g. a cached MetaWorld collection); default: point-reach")
    parser.add_argument("--episodes", type=int, default=300, help="point-reach episodes (default 300)")
    parser.add_argument("--segment-length", type=int, default=10)
    parser.add_argument("--n-feedback", type=int, default=200, help="labeled pairs (default 200)")
    parser.add_argument("--n-pairs", type=int, default=5000, help="augmented pairs aimed for (default 5000)")
    parser.add_argument("--n-candidates", type=int, default=5000)
    parser.add_argument("--epochs", type=int, default=50, help="score ensemble epochs (default 50)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "figures"))
    args = parser.parse_args(argv)

    import torch

    from sb3_pref.augment import CUDAAugmenter
    from sb3_pref.augment.diagnostics import agreement, inter_bucket_accuracy, kl_to_random, save_bucket_accuracy, save_heatmap
    from sb3_pref.data.dataset import OfflineDataset
    from sb3_pref.data.teacher import ScriptedTeacher
    from sb3_pref.envs.point import make_point_dataset
    from sb3_pref.reward import RewardEnsemble

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    t0 = time.perf_counter()
    L = args.segment_length
    if args.dataset:
        ds, name = OfflineDataset.load(args.dataset), Path(args.dataset).stem
    else:
        ds, name = make_point_dataset(args.episodes, seed=0, terminate_on_success=False), "point-reach"
    labeled = ScriptedTeacher(segment_length=L).sample(ds, n_pairs=args.n_feedback, segment_length=L, seed=0)
    score = RewardEnsemble(kind="exp", n_members=7, hidden_sizes=(64, 64), n_epochs=args.epochs, random_state=0)
    score.fit(labeled)
    aug = CUDAAugmenter(n_pairs=args.n_pairs, n_candidates=args.n_candidates, z=3.1, k_max=20, segment_length=L,
                        random_state=0).fit(labeled, score)  # fmt: skip

    ep, st = aug.candidates_
    gt = ds.segment_returns(ep, st, L).astype(np.float64)
    kl, p_aug, p_rand, edges = kl_to_random(aug.pairs_, gt, ds)
    agree = agreement(aug.pairs_, ds)["agreement"]
    acc = inter_bucket_accuracy(gt, aug.buckets_, aug.k_)
    lo, hi = aug.pair_index_
    pair_acc, counts = bucket_pair_agreement(gt, aug.buckets_, lo, hi, aug.k_)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    setting = f"{name}, {len(labeled)} labels, {len(aug.pairs_)} CUDA pairs"
    save_heatmap(p_aug, p_rand, edges, out / "cuda_heatmap.png",
                 title=f"CUDA on {setting}\nP_aug / P_random, KL {kl:.3f}, GT agreement {agree:.3f}")  # fmt: skip
    save_bucket_accuracy(acc, out / "bucket_accuracy.png", title=f"CUDA's {aug.k_} buckets on {setting}",
                         pair_acc=pair_acc, pair_counts=counts)  # fmt: skip
    upper = np.triu(np.ones_like(acc, dtype=bool), 1)
    adjacent = np.diag(acc, 1)
    summary = {
        "dataset": name,
        "segment_length": L,
        "n_labeled": len(labeled),
        "n_pairs": len(aug.pairs_),
        "k": int(aug.k_),
        "kl": kl,
        "agreement": agree,
        "inter_bucket_accuracy_mean": float(np.nanmean(acc[upper])),
        "adjacent_min_max": [float(np.nanmin(adjacent)), float(np.nanmax(adjacent))],
        "pair_agreement_by_bucket_pair_mean": float(np.nanmean(pair_acc[upper])),
        "inter_bucket_accuracy": np.where(np.isnan(acc), None, np.round(acc, 4)).tolist(),
        "pair_agreement": np.where(np.isnan(pair_acc), None, np.round(pair_acc, 4)).tolist(),
        "pair_counts": counts.tolist(),
    }
    (out / "cuda_figures.json").write_text(json.dumps(summary, indent=1) + "\n")  # no timing: same seed, same bytes
    short = {k: v for k, v in summary.items() if k not in ("inter_bucket_accuracy", "pair_agreement", "pair_counts")}
    print(json.dumps({**short, "seconds": round(time.perf_counter() - t0, 1)}))
    print(f"wrote {out / 'cuda_heatmap.png'} and {out / 'bucket_accuracy.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
