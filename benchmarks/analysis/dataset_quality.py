"""Does a dataset's ground-truth return rank its successful episodes first? A markdown table, one row per file.

IQL on the GT reward learns the best return the data support; it succeeds only where the episodes with the best
returns are the successful ones. Per dataset file (any format ``OfflineDataset.load`` reads): episodes, the share
that succeed at any step, the mean return of successful and failed episodes, the success share of the 10 % of
episodes with the highest return, and the correlation of return with success (``OfflineDataset.summary``).

    python benchmarks/analysis/dataset_quality.py ~/.cache/sb3_pref/datasets/*/scripted-e300-s0.npz \\
        ~/.cache/sb3_pref/lire/button-press-topdown.npz

``--csv OUT`` also writes the figures unrounded, one row per file (``data_kind.py --scripted-data`` reads it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


from sb3_pref.data import OfflineDataset
from sb3_pref.utils import DataError


COLUMNS = ["task", "file", "episodes", "succeeding", "return_succeeding", "return_failing", "top10_succeeding",
           "return_success_correlation"]  # fmt: skip


def figures(path: Path) -> dict:
    """The file's figures, unrounded (None where a group is empty or the correlation undefined)."""
    ds = OfflineDataset.load(path)
    ret, ok = ds.episode_returns, ds.episode_successes
    card = ds.summary()
    return {
        "task": ds.metadata.get("env", path.parent.name) if isinstance(ds.metadata, dict) else path.parent.name,
        "file": path.name,
        "episodes": int(ds.n_episodes),
        "succeeding": float(card["success_fraction"]),
        "return_succeeding": float(ret[ok].mean()) if ok.any() else None,
        "return_failing": float(ret[~ok].mean()) if (~ok).any() else None,
        "top10_succeeding": float(card["success_among_top_returns"]),
        "return_success_correlation": card["return_success_correlation"],
    }


def row(f: dict) -> list[str]:
    def num(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    return [f["task"], f["file"], f"{f['episodes']:,}", f"{f['succeeding']:.3f}", num(f["return_succeeding"], ",.0f"),
            num(f["return_failing"], ",.0f"), f"{f['top10_succeeding']:.2f}", num(f["return_success_correlation"], ".2f")]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="dataset files")
    parser.add_argument("--csv", type=Path, default=None, help="also write the figures to this CSV")
    args = parser.parse_args(argv)
    header = ["task", "file", "episodes", "succeeding", "return (succeeding)", "return (failing)",
              "succeeding among the top 10 % returns", "corr(return, success)"]  # fmt: skip
    try:
        found = [figures(p) for p in args.paths]
    except (DataError, FileNotFoundError) as exc:
        print(f"dataset_quality.py: error: {exc}", file=sys.stderr)
        return 2
    rows = [row(f) for f in found]
    if args.csv is not None:
        import pandas as pd

        args.csv.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.csv.with_name(args.csv.name + ".tmp")
        pd.DataFrame(found, columns=COLUMNS).to_csv(tmp, index=False)
        tmp.replace(args.csv)
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
