"""Which grid runs' learned rewards collapsed, what IQL made of them, and what that does to a paired comparison.

A reward collapses when nearly every step sits at the model's lower bound (MR-linear's failure mode,
docs/benchmark.md part 1); its 95th percentile is then a small fraction of the range. Reads
``reward_correlation.py``'s CSV (``reward_p95`` per run), the grid's ``results.csv`` (success) and, when given,
``zero_reward.py``'s CSV (IQL on a zero reward: the floor), and prints three markdown tables: how often each
method's reward collapsed, every collapsed run beside the floor, and the challenger's paired difference to the
baseline split by whether the baseline's reward collapsed.

    python benchmarks/analysis/reward_collapse.py --shape benchmarks/results/grid_reward_correlation.csv \\
        --grid docs/benchmark/grid/results.csv --zero benchmarks/results/zero_reward.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.zoo.stats import _t_interval

KEYS = ["env", "method", "seed"]


def read(path: Path, columns: list[str]) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    table = pd.read_csv(path)
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)}")
    return table


def runs(shape: pd.DataFrame, grid: pd.DataFrame, threshold: float) -> pd.DataFrame:
    """One row per run with a reward file: its reward_p95, success and whether its reward collapsed."""
    table = shape[[*KEYS, "reward_p95"]].merge(grid[[*KEYS, "success_rate"]], on=KEYS)
    return table.assign(collapsed=table.reward_p95 < threshold)


def t_interval(x: np.ndarray) -> str:
    if len(x) < 2:
        return f"{x.mean():+.2f} (n={len(x)})" if len(x) else "- (n=0)"
    lo, hi = _t_interval(x)
    return f"{x.mean():+.2f} [{lo:+.2f}, {hi:+.2f}] (n={len(x)})"


def paired(table: pd.DataFrame, challenger: str, baseline: str) -> pd.DataFrame:
    """challenger - baseline success over the (env, seed) both have, with the baseline's collapse flag."""
    both = table[table.method == challenger].merge(table[table.method == baseline], on=["env", "seed"],
                                                   suffixes=("_c", "_b"))  # fmt: skip
    return pd.DataFrame({"env": both.env, "seed": both.seed, "difference": both.success_rate_c - both.success_rate_b,
                         "baseline_collapsed": both.collapsed_b, "challenger_collapsed": both.collapsed_c})  # fmt: skip


def report(table: pd.DataFrame, zero: pd.DataFrame | None, challenger: str, baseline: str, threshold: float) -> str:
    lines = [f"Collapsed: reward_p95 < {threshold:g}.", "", "| method | collapsed | runs |", "|---|---|---|"]
    for method, g in table.groupby("method"):
        lines.append(f"| {method} | {int(g.collapsed.sum())} | {len(g)} |")
    floor = {} if zero is None else {(r.env, r.seed): r.success_rate for r in zero.itertuples()}
    lines += ["", "| task | method | seed | reward p95 | success | zero reward |", "|---|---|---|---|---|---|"]
    for r in table[table.collapsed].sort_values(KEYS).itertuples():
        z = floor.get((r.env, r.seed))
        lines.append(f"| {r.env} | {r.method} | {r.seed} | {r.reward_p95:.3f} | {r.success_rate:.2f} | "
                     f"{'-' if z is None else f'{z:.2f}'} |")  # fmt: skip
    d = paired(table, challenger, baseline)
    lines += ["", f"| {challenger} - {baseline}, paired | mean [95 % t-interval] |", "|---|---|"]
    for label, rows in [(f"{baseline}'s reward collapsed", d[d.baseline_collapsed]),
                        (f"{baseline}'s reward not collapsed", d[~d.baseline_collapsed]), ("all", d)]:  # fmt: skip
        lines.append(f"| {label} | {t_interval(rows.difference.to_numpy())} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", type=Path, required=True, help="reward_correlation.py's CSV")
    parser.add_argument("--grid", type=Path, required=True, help="the grid's results.csv")
    parser.add_argument("--zero", type=Path, help="zero_reward.py's CSV (the floor column)")
    parser.add_argument("--threshold", type=float, default=0.15, help="reward_p95 below it is collapsed (of [0, 2])")
    parser.add_argument("--challenger", default="cuda")
    parser.add_argument("--baseline", default="mr-linear")
    args = parser.parse_args(argv)
    try:
        if not np.isfinite(args.threshold) or args.threshold <= 0:
            raise ValueError(f"--threshold must be a positive number, got {args.threshold}")
        shape = read(args.shape, [*KEYS, "reward_p95"])
        grid = read(args.grid, [*KEYS, "success_rate"])
        zero = None if args.zero is None else read(args.zero, ["env", "seed", "success_rate"])
    except ValueError as exc:
        print(f"reward_collapse.py: error: {exc}", file=sys.stderr)
        return 2
    print(report(runs(shape, grid, args.threshold), zero, args.challenger, args.baseline, args.threshold))
    return 0


if __name__ == "__main__":
    sys.exit(main())
