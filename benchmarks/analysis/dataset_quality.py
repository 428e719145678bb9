"""Does a dataset's ground-truth return rank its successful episodes first? A markdown table, one row per file.

IQL on the GT reward learns the best return the data support; it succeeds only where the episodes with the best
returns are the successful ones. Per dataset file (any format ``OfflineDataset.load`` reads): episodes, the share
that succeed at any step, the mean return of successful and failed episodes, the success share of the 10 % of
episodes with the highest return, and the correlation of return with success (``OfflineDataset.summary``).

    python benchmarks/analysis/dataset_quality.py ~/.cache/sb3_pref/datasets/*/scripted-e300-s0.npz \\
        ~/.cache/sb3_pref/lire/button-press-topdown.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sb3_pref.data import OfflineDataset
from sb3_pref.utils import DataError


def row(path: Path) -> list[str]:
    ds = OfflineDataset.load(path)
    ret, ok = ds.episode_returns, ds.episode_successes
    card = ds.summary()
    corr = card["return_success_correlation"]

    def mean(x: np.ndarray) -> str:
        return f"{x.mean():,.0f}" if len(x) else "-"

    return [
        ds.metadata.get("env", path.parent.name) if isinstance(ds.metadata, dict) else path.parent.name,
        path.name,
        f"{ds.n_episodes:,}",
        f"{card['success_fraction']:.3f}",
        mean(ret[ok]),
        mean(ret[~ok]),
        f"{card['success_among_top_returns']:.2f}",
        "-" if corr is None else f"{corr:.2f}",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="dataset files")
    args = parser.parse_args(argv)
    header = ["task", "file", "episodes", "succeeding", "return (succeeding)", "return (failing)",
              "succeeding among the top 10 % returns", "corr(return, success)"]  # fmt: skip
    try:
        rows = [row(p) for p in args.paths]
    except (DataError, FileNotFoundError) as exc:
        print(f"dataset_quality.py: error: {exc}", file=sys.stderr)
        return 2
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
