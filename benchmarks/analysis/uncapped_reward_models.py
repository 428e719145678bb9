"""What the grid's reward-model cap costs CUDA: the grid's CUDA runs against the same runs with the cap lifted.

The grid (``-conf iql_grid``) caps every reward model at 3,200 gradient steps, 200 epochs of the 500 labeled pairs
but about 10 of CUDA's ~10,000; a rerun of CUDA with the 200 epochs uncapped (``zoo/benchmark.py ... --train-args
-params reward.max_steps:null``) writes its own results.csv. This script sets those rows, as method ``cuda-uncapped``,
beside the grid's rows of the same tasks and seeds (every other method's included), and writes
the grid's statistics for them under ``--out`` (``sb3_pref.zoo.stats``: stats.md and stats.json, the aggregate,
probability-of-improvement and profile plots), with ``cuda-uncapped`` as the challenger and the grid's capped
``cuda`` as the per-task paired baseline::

    python benchmarks/analysis/uncapped_reward_models.py --grid docs/benchmark/grid/results.csv \\
        --uncapped docs/benchmark/grid_uncapped/results.csv --out docs/benchmark/grid_uncapped/cut3 \\
        --oracle benchmarks/results/cuda_oracle.csv

``--oracle`` takes the rows of ``benchmarks/analysis/cuda_wrong_pairs.py``: its ``uncapped`` variant is the same
experiment (the grid run's own CUDA pairs, trained with the 200 epochs uncapped; its ``unchanged`` variant reproduces the grid's
CUDA runs to the digit), so it fills the tasks and seeds the uncapped results.csv does not hold yet.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sb3_pref.zoo import stats
from sb3_pref.zoo.benchmark import LABELS, BenchmarkError, read_results
from sb3_pref.zoo.stats import _t_interval

UNCAPPED = "cuda-uncapped"
LABEL = "CUDA, reward model uncapped"


def paired_rows(grid: list[dict], uncapped: list[dict], methods: list[str]) -> tuple[list[dict], list[str], list[int]]:
    """The uncapped CUDA rows as ``cuda-uncapped`` plus the grid's rows of ``methods`` on their tasks and seeds;
    the tasks (in the grid's order) and the seeds they cover."""
    done = {(r["env"], int(r["seed"])) for r in uncapped if r["method"] == "cuda" and r.get("success_rate") is not None}
    if not done:
        raise BenchmarkError("--uncapped: no finished cuda run")
    missing = sorted(k for k in done if not any((r["env"], int(r["seed"]), r["method"]) == (*k, "cuda") for r in grid))
    if missing:
        env, seed = missing[0]
        raise BenchmarkError(f"--grid: no cuda run of {env} seed {seed} to pair with the uncapped one")
    envs = list(dict.fromkeys(r["env"] for r in grid if (r["env"], int(r["seed"])) in done))
    rows = [{**r, "method": UNCAPPED} for r in uncapped if r["method"] == "cuda" and (r["env"], int(r["seed"])) in done]
    rows += [r for r in grid if r["method"] in methods and (r["env"], int(r["seed"])) in done]
    return rows, envs, sorted({s for _, s in done})


def oracle_rows(path: Path, uncapped: list[dict]) -> list[dict]:
    """cuda_wrong_pairs.py's ``uncapped`` rows as uncapped cuda rows, for the tasks and seeds ``uncapped`` lacks."""
    import pandas as pd

    if not path.is_file():
        raise BenchmarkError(f"--oracle {path}: no such file")
    frame = pd.read_csv(path)
    missing = [c for c in ("env", "seed", "variant", "success_rate") if c not in frame.columns]
    if missing:
        raise BenchmarkError(f"--oracle {path}: no column {', '.join(missing)} (cuda_wrong_pairs.py writes them)")
    have = {(r["env"], int(r["seed"])) for r in uncapped if r["method"] == "cuda"}
    records = [r for r in frame.to_dict("records") if r["variant"] == "uncapped"]
    return [{"env": r["env"], "method": "cuda", "seed": int(r["seed"]), "success_rate": float(r["success_rate"]),
             "reward_pearson": r.get("reward_pearson"), "run": None}
            for r in records if (r["env"], int(r["seed"])) not in have]  # fmt: skip


def pooled(rows: list[dict], methods: list[str], seeds: list[int]) -> str:
    """``cuda-uncapped`` minus each method over every (task, seed) pair both have, and per seed: the mean, its 95 %
    t-interval over the pairs, and how many pairs went up, down or stayed level."""
    rate = {(r["env"], int(r["seed"]), r["method"]): float(r["success_rate"]) for r in rows}
    lines = [f"| {UNCAPPED} - method, paired over (task, seed) | seeds | mean [95 % t-interval] | up / down / level |",
             "|---|---|---|---|"]  # fmt: skip
    for method in methods:
        for label, keep in [("all", seeds), *((str(s), [s]) for s in seeds)]:
            d = np.array([v - rate[(e, s, method)] for (e, s, m), v in rate.items()
                          if m == UNCAPPED and s in keep and (e, s, method) in rate])  # fmt: skip
            if len(d) == 0:
                continue
            cell = f"{d.mean():+.2f}"
            if len(d) > 1:
                lo, hi = _t_interval(d)
                cell += f" [{lo:+.2f}, {hi:+.2f}]"
            counts = f"{(d > 1e-9).sum()} / {(d < -1e-9).sum()} / {(np.abs(d) <= 1e-9).sum()}"
            lines.append(f"| {method} | {label} | {cell} (n={len(d)}) | {counts} |")
    return "\n".join(lines)


SHAPE = ["pearson", "within_episode_pearson", "reward_p95"]


def shape_change(capped: Path, uncapped: Path) -> str:
    """The reward's shape, capped against uncapped, over the (task, seed) pairs both ``reward_correlation.py`` CSVs
    hold a cuda run of: each column's mean before and after, and on how many pairs it fell."""
    import pandas as pd

    frames = []
    for flag, path in (("--shape", capped), ("--shape-uncapped", uncapped)):
        if not path.is_file():
            raise BenchmarkError(f"{flag} {path}: no such file")
        frame = pd.read_csv(path)
        missing = [c for c in ("env", "seed", "method", *SHAPE) if c not in frame.columns]
        if missing:
            raise BenchmarkError(f"{flag} {path}: no column {', '.join(missing)} (reward_correlation.py writes them)")
        frames.append(frame[frame.method == "cuda"][["env", "seed", *SHAPE]])
    both = frames[0].merge(frames[1], on=["env", "seed"], suffixes=("_c", "_u"))
    lines = [f"| reward, capped -> uncapped ({len(both)} pairs) | capped | uncapped | lower on |", "|---|---|---|---|"]
    for c in SHAPE:
        lines.append(f"| {c} | {both[c + '_c'].mean():.3f} | {both[c + '_u'].mean():.3f} | "
                     f"{int((both[c + '_u'] < both[c + '_c']).sum())} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", type=Path, required=True, help="the grid's results.csv (its capped cuda rows)")
    p.add_argument("--uncapped", type=Path, required=True, help="the results.csv of the uncapped cuda runs")
    p.add_argument("--out", type=Path, required=True, help="the folder of stats.md and the plots")
    p.add_argument("--methods", nargs="+", default=["gt", "mr-linear", "confidence", "cuda"],
                   help="the grid's methods set beside cuda-uncapped")  # fmt: skip
    p.add_argument("--oracle", type=Path, help="cuda_wrong_pairs.py's rows: its uncapped runs fill what --uncapped lacks")
    p.add_argument("--bootstrap-reps", type=int, default=stats.DEFAULT_REPS)
    p.add_argument("--shape", type=Path, help="reward_correlation.py's CSV of the grid (capped) runs")
    p.add_argument("--shape-uncapped", type=Path, help="reward_correlation.py's CSV of the uncapped runs")
    args = p.parse_args(argv)
    try:
        uncapped = read_results(args.uncapped)
        if args.oracle is not None:
            uncapped += oracle_rows(args.oracle, uncapped)
        rows, envs, seeds = paired_rows(read_results(args.grid), uncapped, args.methods)
        methods = [m for m in args.methods if any(r["method"] == m for r in rows)] + [UNCAPPED]
        args.out.mkdir(parents=True, exist_ok=True)
        if (args.shape is None) != (args.shape_uncapped is None):
            raise BenchmarkError("--shape and --shape-uncapped go together")
        shape = None if args.shape is None else shape_change(args.shape, args.shape_uncapped)
        paths = stats.write(args.out, rows, envs, methods, {e: "success_rate" for e in envs}, args.bootstrap_reps,
                            {**LABELS, UNCAPPED: LABEL}, None, UNCAPPED, "cuda")  # fmt: skip
    except (BenchmarkError, ValueError, stats.StatsUnavailable) as exc:
        print(f"uncapped_reward_models.py: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(envs)} tasks x seeds {', '.join(map(str, seeds))}: " + ", ".join(str(p) for p in paths.values()))
    print(pooled(rows, methods[:-1], seeds))
    if shape is not None:
        print(shape)
    return 0


if __name__ == "__main__":
    sys.exit(main())
