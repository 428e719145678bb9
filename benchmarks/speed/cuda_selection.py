"""Time CUDA's selection step (k search, allocation, filtering) against the naive scikit-learn k search.

    python benchmarks/speed/cuda_selection.py                    # 10,000 synthetic R-hat values
    python benchmarks/speed/cuda_selection.py --values stats.npz # real R-hat / u (arrays R and u), e.g. from the CLI

Prints the naive time (KMeans + silhouette_score for every k), ours, the ratio, and checks that both pick the
same k with the same silhouette score. The timings go to ``benchmarks/results/speed/cuda_selection.csv``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments


def naive_search(R: np.ndarray, k_min: int, k_max: int, seed: int) -> tuple[int, dict[int, float]]:
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score

    scores = {}
    for k in range(k_min, k_max + 1):
        labels = KMeans(n_clusters=k, init="k-means++", n_init=1, random_state=seed).fit(R[:, None]).labels_
        scores[k] = float(silhouette_score(R[:, None], labels))
    return max(scores, key=scores.get), scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--values", default=None, help=".npz with arrays R (and u) of candidate segments")
    parser.add_argument("--n", type=int, default=10_000, help="synthetic candidates")
    parser.add_argument("--n-pairs", type=int, default=10_000)
    parser.add_argument("--k-max", type=int, default=20)
    parser.add_argument("--z", type=float, default=3.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-naive", action="store_true")
    add_arguments(parser)
    args = parser.parse_args(argv)
    params = {"values": args.values, "n": args.n, "n_pairs": args.n_pairs, "k_max": args.k_max, "z": args.z}
    rec = Recorder.from_args("cuda_selection", args, params)
    print(rec.header())

    from sb3_pref.augment.cuda import allocate, sample_separated_pairs
    from sb3_pref.augment.silhouette import search_k

    if args.values:
        data = np.load(args.values)
        R = data["R"].astype(np.float64)
        u = data["u"].astype(np.float64) if "u" in data.files else np.zeros_like(R)
    else:
        rng = np.random.default_rng(args.seed)
        # skewed like MR-exp returns of a mixed-quality dataset: most segments low, a tail of good ones
        R = np.concatenate([rng.normal(-15, 3, int(args.n * 0.7)), rng.normal(0, 5, int(args.n * 0.2)),
                            rng.normal(12, 4, args.n - int(args.n * 0.7) - int(args.n * 0.2))])
        u = np.abs(rng.normal(0.8, 0.3, args.n))
    k_min, k_max = args.k_max // 2, args.k_max
    print(f"{len(R)} candidates, k in [{k_min}, {k_max}], n = {args.n_pairs}, z = {args.z}")

    t0 = time.perf_counter()
    k, buckets, scores = search_k(R, k_min, k_max, random_state=args.seed)
    t1 = time.perf_counter()
    alloc = allocate(np.bincount(buckets, minlength=k), args.n_pairs)
    a, _b, _valid = sample_separated_pairs(R + args.z * u, R - args.z * u, buckets, alloc, np.random.default_rng(args.seed))
    t2 = time.perf_counter()
    ours_k, ours_total = t1 - t0, t2 - t0
    print(f"ours:  k search {ours_k:.3f} s, allocation + filtering {t2 - t1:.3f} s, total {ours_total:.3f} s "
          f"-> k = {k} (silhouette {scores[k]:.6f}), {len(a)} pairs (allocated {alloc.sum()})")
    rec.add("ours: k search", ours_k, position=0)
    rec.add("ours: whole selection", ours_total, position=1)
    if args.skip_naive:
        rec.write()
        return 0
    t0 = time.perf_counter()
    k_ref, scores_ref = naive_search(R, k_min, k_max, args.seed)
    naive = time.perf_counter() - t0
    same = k_ref == k and all(abs(scores_ref[kk] - scores[kk]) < 1e-9 for kk in scores_ref)
    print(f"naive: sklearn KMeans + silhouette_score {naive:.3f} s -> k = {k_ref} (silhouette {scores_ref[k_ref]:.6f})")
    print(f"speed-up of the k search: {naive / ours_k:.1f}x; of the whole selection vs the naive k search alone: "
          f"{naive / ours_total:.1f}x; same k and scores: {same}")
    rec.add("naive: sklearn k search", naive, position=2)
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
