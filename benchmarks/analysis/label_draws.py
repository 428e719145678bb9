"""How much of the answer belongs to one draw of 500 labels? The same tasks, methods and seeds on other pair sets.

The grid draws one pair set per task (``feedback.seed: 0``) and every method and seed sees it, as in the paper, so
its seed intervals cannot see the draw. Rerunning a few tasks with ``-params feedback.seed:K`` for other K gives,
per task and method: the mean success on each pair set, the spread of those means between pair sets and the seed
spread within one; and for the gain CUDA - MR-linear (paired by seed within a pair set) a one-way random-effects
split of its variance into a pair-set part and a seed part (method of moments: sigma^2_pairs = max(0, (MS_between -
MS_within) / n_seeds), sigma^2_seeds = MS_within), and whether its sign is the same on every pair set. GT uses no
labels: its runs are the same for every pair set, taken from the first file.

    python benchmarks/analysis/label_draws.py --envs button-press-topdown sweep-into --seeds 0 1 2 \\
        --pair-set 0=docs/benchmark/lire_grid/results.csv --pair-set 1=docs/benchmark/lire_pairs_1/results.csv \\
        --pair-set 2=docs/benchmark/lire_pairs_2/results.csv --out docs/benchmark/lire_pairs.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.stats import _t_interval

CHALLENGER, BASELINE = "cuda", "mr-linear"
METHODS = ("gt", BASELINE, CHALLENGER)


def parse_pair_set(text: str) -> tuple[int, Path]:
    key, sep, path = text.partition("=")
    if not sep or not key.strip().lstrip("-").isdigit() or not path:
        raise ValueError(f"--pair-set takes K=RESULTS.csv (K the feedback seed), got {text!r}")
    return int(key), Path(path)


def read(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    table = pd.read_csv(path)
    missing = [c for c in ("env", "method", "seed", "success_rate") if c not in table.columns]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)}")
    return table


def scores(table: pd.DataFrame, env: str, method: str, seeds: list[int]) -> dict[int, float]:
    rows = table[(table["env"] == env) & (table["method"] == method) & table["seed"].isin(seeds)]
    return {int(s): float(v) for s, v in zip(rows["seed"], rows["success_rate"], strict=True)}


def variance_split(groups: list[np.ndarray]) -> dict[str, float]:
    """One-way random-effects components of equal-size ``groups`` (method of moments)."""
    n = groups[0].size
    means = np.array([g.mean() for g in groups])
    ms_within = float(np.mean([g.var(ddof=1) for g in groups]))
    ms_between = float(n * means.var(ddof=1))
    pairs = max(0.0, (ms_between - ms_within) / n)
    total = pairs + ms_within
    return {"pairs": pairs, "seeds": ms_within, "pairs_share": pairs / total if total > 0 else float("nan")}


def compute(tables: dict[int, pd.DataFrame], envs: list[str], seeds: list[int]) -> list[dict]:
    """Per task: each method's successes per pair set (GT's from the first table only), and the gains."""
    keys = list(tables)
    out = []
    for env in envs:
        per_method = {}
        for method in METHODS:
            sets = [keys[0]] if method == "gt" else keys
            per_method[method] = {k: scores(tables[k], env, method, seeds) for k in sets}
        gains = {}
        for k in keys:
            x, y = per_method[CHALLENGER][k], per_method[BASELINE][k]
            both = [s for s in seeds if s in x and s in y]
            if both != seeds:
                raise ValueError(f"pair set {k}, {env}: {CHALLENGER} and {BASELINE} need seeds {seeds}, both have {both}")
            gains[k] = np.array([x[s] - y[s] for s in seeds])
        row = {"env": env, "methods": per_method, "gains": gains,
               "gain_ci": {k: _t_interval(g) for k, g in gains.items()},
               "same_sign": len({int(np.sign(round(float(g.mean()), 9))) for g in gains.values()}) == 1}  # fmt: skip
        if len(keys) >= 2 and len(seeds) >= 2:
            row["split"] = variance_split([gains[k] for k in keys])
        out.append(row)
    return out


def to_markdown(rows: list[dict], keys: list[int], seeds: list[int], command: str) -> str:
    head = " | ".join(f"pair set {k}" for k in keys)
    lines = ["# Label-draw robustness", "",
             f"Success over 50 final episodes; a cell is the mean over seeds {', '.join(map(str, seeds))} ± the sample "
             "std over them (ddof = 1). \"between\": the sample std of the pair sets' means; \"within\": the mean of "
             "the pair sets' seed stds. GT uses no labels: one set of runs for every pair set.", "",
             f"| task | method | {head} | between | within |", "|---|---|" + "---|" * len(keys) + "---|---|"]  # fmt: skip
    for r in rows:
        for method in METHODS:
            by_set = r["methods"][method]
            cells, means, stds = [], [], []
            for k in keys:
                v = np.array(list(by_set.get(k, by_set[keys[0]]).values()))
                if v.size == 0:
                    cells.append("-")
                    continue
                sd = float(v.std(ddof=1)) if v.size > 1 else float("nan")
                cells.append(f"{v.mean():.2f} ± {sd:.2f}" if np.isfinite(sd) else f"{v.mean():.2f}")
                means.append(v.mean())
                stds.append(sd)
            between = f"{np.std(means, ddof=1):.2f}" if method != "gt" and len(means) > 1 else "-"
            within = f"{np.nanmean(stds):.2f}" if stds and np.isfinite(stds).any() else "-"
            lines.append(f"| {r['env']} | {method} | " + " | ".join(cells) + f" | {between} | {within} |")
    lines += ["", f"The gain {CHALLENGER} - {BASELINE}, paired by seed, mean [95 % t-interval over seeds] per pair set; "
              "its variance split into a pair-set part and a seed part (one-way random effects, method of moments):",
              "", f"| task | {head} | same sign on every pair set | sigma, pair sets | sigma, seeds | pair sets' share of "
              "the variance |", "|---|" + "---|" * len(keys) + "---|---|---|---|"]  # fmt: skip
    for r in rows:
        cells = [f"{r['gains'][k].mean():+.2f} [{r['gain_ci'][k][0]:+.2f}, {r['gain_ci'][k][1]:+.2f}]" for k in keys]
        split = r.get("split")
        tail = (f"{np.sqrt(split['pairs']):.3f} | {np.sqrt(split['seeds']):.3f} | {split['pairs_share']:.2f}"
                if split else "- | - | -")  # fmt: skip
        lines.append(f"| {r['env']} | " + " | ".join(cells) + f" | {'yes' if r['same_sign'] else 'no'} | {tail} |")
    lines += ["", "```bash", command, "```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair-set", action="append", required=True, metavar="K=RESULTS.csv",
                        help="a pair set's results (repeat; the first is also GT's)")  # fmt: skip
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=None, help="markdown file (default: print)")
    args = parser.parse_args(argv)
    try:
        pairs = [parse_pair_set(p) for p in args.pair_set]
        keys = [k for k, _ in pairs]
        if len(set(keys)) != len(keys):
            raise ValueError(f"--pair-set: pair set {max(keys, key=keys.count)} given twice")
        tables = {k: read(path) for k, path in pairs}
        rows = compute(tables, args.envs, sorted(args.seeds))
    except ValueError as exc:
        print(f"label_draws.py: error: {exc}", file=sys.stderr)
        return 2
    command = "python benchmarks/analysis/label_draws.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = to_markdown(rows, keys, sorted(args.seeds), command)
    if args.out is None:
        print(text)
    else:
        with atomic_path(args.out) as tmp:
            tmp.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
