"""How much of a benchmark grid's differences between two methods the seed and the evaluation alone would give.

Reads a ``zoo/benchmark.py`` results.csv (``--results``; the runs' evaluations.npz next to it, as ``--publish``
writes them) and prints, in markdown:

- per task and seed, the difference in final success ``--method`` minus ``--baseline`` and its z, the difference
  over the binomial standard error of two rates of ``--episodes`` episodes each (|z| > 1.96: beyond what the
  evaluation's episodes alone give 5 % of the time); the difference in reward Pearson with GT; and GT's spread over
  the seeds (GT's reward and dataset are the same on every seed, so its spread is the IQL seed and the evaluation
  alone);
- over all (task, seed) pairs: how many differences pass |z| > 1.96, and the correlation of the success difference
  with the Pearson difference (if a better-correlated reward is what makes a method win, it is positive);
- per method, the mean rise in success over the last interval of the learning curve (intermediate evaluations):
  a curve still rising at the budget makes the final rate depend on how fast each run climbs.

    python benchmarks/analysis/grid_noise.py --results docs/benchmark/grid/results.csv --method cuda --baseline mr-linear
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sb3_pref.zoo.benchmark import BenchmarkError, read_results

Z_95 = 1.96


def z_of_difference(p: float, q: float, n: int) -> float | None:
    """(p - q) over the standard error of the difference of two independent rates of ``n`` episodes each; None where
    both rates are 0 or 1 (no spread to measure against)."""
    se = np.sqrt((p * (1 - p) + q * (1 - q)) / n)
    return None if se == 0 else float((p - q) / se)


def pairs(rows: list[dict], method: str, baseline: str) -> list[dict]:
    """One record per (task, seed) both methods finished: their success rates and the difference of their Pearsons."""
    by_key = {(r["env"], r["method"], r["seed"]): r for r in rows}
    out = []
    for (env, m, seed), row in by_key.items():
        base = by_key.get((env, baseline, seed))
        if m != method or base is None or row["success_rate"] is None or base["success_rate"] is None:
            continue
        out.append({"env": env, "seed": seed, "method": row["success_rate"], "baseline": base["success_rate"],
                    "pearson_diff": None if row["reward_pearson"] is None or base["reward_pearson"] is None
                    else row["reward_pearson"] - base["reward_pearson"]})  # fmt: skip
    return sorted(out, key=lambda p: (p["env"], p["seed"]))


def gt_spread(rows: list[dict], env: str) -> float | None:
    """max - min of GT's final success over the seeds it finished on ``env`` (None with fewer than two)."""
    rates = [r["success_rate"] for r in rows if r["env"] == env and r["method"] == "gt" and r["success_rate"] is not None]
    return max(rates) - min(rates) if len(rates) >= 2 else None


def last_rise(rows: list[dict], method: str) -> tuple[float, int] | None:
    """Mean over ``method``'s runs of the success at the curve's last evaluation minus the one before, and the runs."""
    rises = [r["curve_success"][-1] - r["curve_success"][-2] for r in rows
             if r["method"] == method and len(r.get("curve_success") or []) >= 2]  # fmt: skip
    return (float(np.mean(rises)), len(rises)) if rises else None


def _fmt(x: float | None, spec: str = "+.2f") -> str:
    return "-" if x is None else format(x, spec)


def report(rows: list[dict], method: str, baseline: str, episodes: int) -> str:
    found = pairs(rows, method, baseline)
    if not found:
        raise BenchmarkError(f"no (task, seed) on which both {method!r} and {baseline!r} finished")
    lines = [f"| task | seed | {method} - {baseline} | z | Pearson difference | GT's spread over seeds |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    zs, diffs, pearson_diffs = [], [], []
    for p in found:
        diff = p["method"] - p["baseline"]
        z = z_of_difference(p["method"], p["baseline"], episodes)
        zs.append(z)
        if p["pearson_diff"] is not None:
            diffs.append(diff)
            pearson_diffs.append(p["pearson_diff"])
        lines.append(f"| {p['env']} | {p['seed']} | {diff:+.2f} | {_fmt(z)} | {_fmt(p['pearson_diff'], '+.3f')} | "
                     f"{_fmt(gt_spread(rows, p['env']), '.2f')} |")  # fmt: skip
    measured = [z for z in zs if z is not None]
    beyond = sum(abs(z) > Z_95 for z in measured)
    lines += ["", f"{len(found)} (task, seed) pairs; |z| > {Z_95} on {beyond} of the {len(measured)} with a spread "
              f"({sum(z > Z_95 for z in measured)} for {method}, {sum(z < -Z_95 for z in measured)} against; "
              f"{len(measured) * 0.05:.1f} expected by chance alone)."]  # fmt: skip
    if len(diffs) >= 3:
        r = float(np.corrcoef(diffs, pearson_diffs)[0, 1])
        lines.append(f"Correlation of the success difference with the Pearson difference over {len(diffs)} pairs: "
                     f"{r:+.2f}.")  # fmt: skip
    lines += ["", "| method | mean rise in success over the curve's last interval | runs |", "|---|---|---|"]
    for m in dict.fromkeys(r["method"] for r in rows):
        rise = last_rise(rows, m)
        if rise is not None:
            lines.append(f"| {m} | {rise[0]:+.3f} | {rise[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/benchmark/grid/results.csv"))
    parser.add_argument("--method", default="cuda")
    parser.add_argument("--baseline", default="mr-linear")
    parser.add_argument("--episodes", type=int, default=50, help="final evaluation episodes per run (the grid's 50)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        print(f"error: --episodes must be at least 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        print(report(read_results(args.results), args.method, args.baseline, args.episodes))
    except BenchmarkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
