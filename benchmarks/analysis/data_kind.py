"""Does the kind of data explain the scripted grid's weaker result? CUDA's gain over MR-linear on two grids side by side.

The scripted grid (docs/benchmark/grid: scripted-expert mixtures, 20-39 % successful episodes) and the LiRE-style
grid (docs/benchmark/lire_grid: SAC buffers cut at our SAC's 50 % point, a few per cent) run the same methods with
the same settings on the same 8 tasks; only the data differ. Per task: the data's share of successful episodes, GT,
MR-linear and CUDA (mean over the seeds), and the paired gain CUDA - MR-linear with its 95 % t-interval over seeds,
on each grid, beside the paper's Table 2 difference. Over tasks: each grid's mean gain, and the LiRE-style gain
minus the scripted gain, with a hierarchical bootstrap (tasks drawn once for both grids, then each grid's seeds
within each task, CUDA and MR-linear of a seed together) and a Wilcoxon signed-rank test over the 8 per-task
differences; and the tasks where a grid has no headroom (every method's mean at least 0.95 or at most 0.05).

    python benchmarks/analysis/data_kind.py --scripted docs/benchmark/grid/results.csv \\
        --lire docs/benchmark/lire_grid/results.csv --seeds 0 1 2 \\
        --scripted-data benchmarks/results/scripted_datasets.csv --lire-data benchmarks/results/lire_buffers.csv \\
        --out docs/benchmark/lire_grid/data_kind.md --figure docs/benchmark/lire_grid/data_kind.png

``--scripted-data`` is ``dataset_quality.py --csv``'s file for the scripted datasets, ``--lire-data`` the buffers'
CSV of ``lire_buffers.py`` (the own-50 % cut's row where our SAC reached 50 %, the q cut's otherwise).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.paper import TABLE2, paper_value
from sb3_pref.zoo.stats import _t_interval
from sb3_pref.zoo.task_stats import BOOTSTRAP_SEED, DEFAULT_REPS, _percentile_interval, wilcoxon_task_means

CHALLENGER, BASELINE = "cuda", "mr-linear"
METHODS = ("gt", BASELINE, CHALLENGER)
GRIDS = ("scripted", "lire")
GRID_NAMES = {"scripted": "scripted", "lire": "LiRE-style"}
CEILING, FLOOR = 0.95, 0.05


def read_csv(path: Path, columns: list[str], what: str) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such file")
    table = pd.read_csv(path)
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{what} {path}: no column {', '.join(missing)}")
    return table


def grid_scores(table: pd.DataFrame, seeds: list[int] | None) -> dict[str, dict[str, dict[int, float]]]:
    """env -> method -> {seed: success} for the methods of METHODS (and ``seeds``, when given)."""
    out: dict[str, dict[str, dict[int, float]]] = {}
    for row in table.itertuples(index=False):
        if row.method not in METHODS or (seeds is not None and int(row.seed) not in seeds):
            continue
        if not np.isfinite(float(row.success_rate)):
            raise ValueError(f"run {row.env}/{row.method}/seed_{row.seed}: success_rate is {row.success_rate}")
        out.setdefault(row.env, {}).setdefault(row.method, {})[int(row.seed)] = float(row.success_rate)
    return out


def paired(scores: dict[str, dict[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """CUDA's and MR-linear's successes over the seeds both have."""
    x, y = scores.get(CHALLENGER, {}), scores.get(BASELINE, {})
    seeds = sorted(set(x) & set(y))
    return np.array([x[s] for s in seeds]), np.array([y[s] for s in seeds])


def scripted_shares(path: Path | None) -> dict[str, float]:
    if path is None:
        return {}
    table = read_csv(path, ["task", "succeeding"], "--scripted-data")
    return dict(zip(table["task"], table["succeeding"].astype(float), strict=True))


def lire_shares(path: Path | None) -> dict[str, tuple[float, str]]:
    """env -> (success fraction, cut) of the buffer the grid uses: own-50 % where reached, else the q cut."""
    if path is None:
        return {}
    table = read_csv(path, ["env", "seed", "cut", "success_fraction", "success_50_step"], "--lire-data")
    out: dict[str, tuple[float, str]] = {}
    for env, rows in table[table["seed"] == 0].groupby("env"):
        own = rows[(rows["cut"] == "success50") & rows["success_50_step"].notna()]
        pick = own if len(own) else rows[rows["cut"] == "q"]
        if len(pick):
            out[env] = (float(pick["success_fraction"].iloc[0]), str(pick["cut"].iloc[0]))
    return out


def headroom(scores: dict[str, dict[int, float]]) -> str:
    means = [np.mean(list(scores[m].values())) for m in METHODS if scores.get(m)]
    if means and min(means) >= CEILING:
        return "ceiling"
    if means and max(means) <= FLOOR:
        return "floor"
    return ""


def bootstrap_gap(lire: list[tuple[np.ndarray, np.ndarray]], scripted: list[tuple[np.ndarray, np.ndarray]],
                  reps: int, seed: int) -> tuple[tuple[float, tuple[float, float]], ...]:
    """Mean gain of each grid and their difference (LiRE-style - scripted), each with a hierarchical interval.

    A repetition draws the tasks once for both grids, then, per drawn task and grid, that grid's seeds with
    replacement (CUDA and MR-linear of one seed stay together: they share the seed's dataset draw and start states)."""

    def gain(pairs: list[tuple[np.ndarray, np.ndarray]]) -> float:
        return float(np.mean([np.mean(x - y) for x, y in pairs]))

    points = (gain(lire), gain(scripted))
    rng = np.random.RandomState(seed)
    values = np.empty((reps, 2))
    n = len(lire)
    for i in range(reps):
        tasks = rng.choice(n, n, replace=True)
        for g, grid in enumerate((lire, scripted)):
            draws = []
            for t in tasks:
                x, y = grid[t]
                idx = rng.choice(x.size, x.size, replace=True)
                draws.append((x[idx], y[idx]))
            values[i, g] = gain(draws)
    return ((points[0], _percentile_interval(values[:, 0], 0.95)),
            (points[1], _percentile_interval(values[:, 1], 0.95)),
            (points[0] - points[1], _percentile_interval(values[:, 0] - values[:, 1], 0.95)))  # fmt: skip


def compute(grids: dict[str, dict], shares: dict[str, dict], reps: int, seed: int) -> dict:
    both = sorted(e for e in grids["lire"] if e in grids["scripted"])
    unpaired = [e for e in both if paired(grids["scripted"][e])[0].size == 0]
    if unpaired:
        raise ValueError(f"scripted grid, {unpaired[0]}: no seed with runs of both {CHALLENGER} and {BASELINE}")
    # a LiRE-style task without a seed of both methods yet is left out and listed (a grid still running)
    envs = [e for e in both if paired(grids["lire"][e])[0].size > 0]
    if not envs:
        raise ValueError(f"no task of the LiRE-style grid has a seed with runs of both {CHALLENGER} and {BASELINE} yet")
    rows, pairs = [], {g: [] for g in GRIDS}
    for env in envs:
        row: dict = {"env": env}
        for g in GRIDS:
            s = grids[g][env]
            x, y = paired(s)
            pairs[g].append((x, y))
            d = x - y
            row[g] = {"share": shares[g].get(env), "n": int(x.size), "gain": float(d.mean()), "ci": _t_interval(d),
                      "headroom": headroom(s),
                      **{m: (float(np.mean(list(s[m].values()))) if s.get(m) else None) for m in METHODS}}  # fmt: skip
        ours = [paper_value(TABLE2, m, env) for m in (CHALLENGER, BASELINE)]
        row["paper"] = None if None in ours else ours[0][0] - ours[1][0]
        rows.append(row)
    out: dict = {"envs": envs, "rows": rows, "bootstrap": {"reps": reps, "seed": seed},
                 "pending": [e for e in both if e not in envs]}
    if len(envs) >= 3:
        lire, scripted, gap = bootstrap_gap(pairs["lire"], pairs["scripted"], reps, seed)
        out["pooled"] = {"lire": lire, "scripted": scripted, "gap": gap}
        out["wilcoxon"] = wilcoxon_task_means(np.array([r["lire"]["gain"] for r in rows]),
                                              np.array([r["scripted"]["gain"] for r in rows]))
        roomy = [i for i, r in enumerate(rows) if not r["scripted"]["headroom"] and not r["lire"]["headroom"]]
        out["with_headroom"] = {"envs": [envs[i] for i in roomy],
                                "lire": float(np.mean([rows[i]["lire"]["gain"] for i in roomy])) if roomy else None,
                                "scripted": float(np.mean([rows[i]["scripted"]["gain"] for i in roomy])) if roomy else None}  # fmt: skip
    return out


def _num(x: float | None, digits: int = 2, sign: bool = False) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{x:+.{digits}f}" if sign else f"{x:.{digits}f}"


def _gain(cell: dict) -> str:
    lo, hi = cell["ci"]
    text = _num(cell["gain"], sign=True) + (f" [{lo:+.2f}, {hi:+.2f}]" if np.isfinite(lo) else "")
    return text + f" (n={cell['n']}" + (f", {cell['headroom']})" if cell["headroom"] else ")")


def to_markdown(result: dict, command: str) -> str:
    lines = ["# CUDA - MR-linear on scripted and on LiRE-style data", "",
             "Success over 50 final episodes, mean over the seeds each grid has for both methods (n); the gain is "
             "CUDA - MR-linear paired by seed, with its 95 % t-interval over seeds. \"ceiling\" / \"floor\": every "
             f"method's mean at least {CEILING} / at most {FLOOR} on that grid.", "",
             "| task | data: successful episodes, scripted / LiRE-style | GT | MR-linear | CUDA | gain, scripted | "
             "gain, LiRE-style | paper (Table 2) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in result["rows"]:
        s, lv = r["scripted"], r["lire"]
        lines.append(f"| {r['env']} | {_num(s['share'])} / {_num(lv['share'])} | "
                     + " | ".join(f"{_num(s[m])} / {_num(lv[m])}" for m in METHODS)
                     + f" | {_gain(s)} | {_gain(lv)} | {_num(r['paper'], sign=True)} |")  # fmt: skip
    lines += ["", "GT, MR-linear and CUDA cells: scripted / LiRE-style.", ""]
    if result.get("pending"):
        lines += [f"Not yet in the LiRE-style grid with runs of both methods for a seed: {', '.join(result['pending'])}.", ""]
    if "pooled" in result:
        p, w, h, b = result["pooled"], result["wilcoxon"], result["with_headroom"], result["bootstrap"]

        def est(e: tuple[float, tuple[float, float]]) -> str:
            return f"{e[0]:+.3f} [{e[1][0]:+.3f}, {e[1][1]:+.3f}]"

        paper = [r["paper"] for r in result["rows"] if r["paper"] is not None]
        lines += [f"## Over the {len(result['envs'])} tasks", "",
                  f"Hierarchical bootstrap ({b['reps']} repetitions, seed {b['seed']}, 95 % percentile intervals): "
                  "tasks drawn once for both grids, then each grid's seeds within each task. What is random: tasks "
                  "and seeds.", "",
                  "| statistic | estimate |", "|---|---|",
                  f"| mean gain, scripted data | {est(p['scripted'])} |",
                  f"| mean gain, LiRE-style data | {est(p['lire'])} |",
                  f"| LiRE-style - scripted | {est(p['gap'])} |",
                  f"| paper's mean gain (Table 2) | {np.mean(paper):+.3f} |" if paper else "| paper's mean gain | - |",
                  "| Wilcoxon signed-rank, LiRE-style gain against scripted gain over the task means (two-sided) | "
                  + (f"p = {w['p_value']:.3f} ({w['up']} up, {w['down']} down, {w['n_tasks'] - w['n_nonzero']} equal)"
                     if w["p_value"] is not None else w.get("note", "-")) + " |",
                  f"| mean gain on the {len(h['envs'])} tasks with headroom on both grids, scripted / LiRE-style | "
                  f"{_num(h['scripted'], 3, True)} / {_num(h['lire'], 3, True)} |", ""]  # fmt: skip
    lines += ["```bash", command, "```", ""]
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 0.45 * len(rows) + 1.6), gridspec_kw={"width_ratios": [3, 2]})
    y = np.arange(len(rows))[::-1]
    for g, (marker, color, off) in zip(GRIDS, (("o", "tab:gray", 0.15), ("s", "tab:red", -0.15)), strict=True):
        gains = np.array([r[g]["gain"] for r in rows])
        ci = np.array([r[g]["ci"] for r in rows])
        err = np.where(np.isfinite(ci), np.abs(ci - gains[:, None]), 0.0).T
        ax.errorbar(gains, y + off, xerr=err, fmt=marker, color=color, capsize=3, label=f"{GRID_NAMES[g]} data")
        known = [(r[g]["share"], gain) for r, gain in zip(rows, gains, strict=True) if r[g]["share"] is not None]
        if known:
            bx.scatter(*zip(*known, strict=True), marker=marker, color=color, label=GRID_NAMES[g])
    paper = [(r["paper"], yy) for r, yy in zip(rows, y, strict=True) if r["paper"] is not None]
    if paper:
        ax.scatter(*zip(*paper, strict=True), marker="x", color="black", label="paper (Table 2)", zorder=3)
    ax.axvline(0.0, color="black", lw=0.8)
    ax.set_yticks(y, [r["env"] for r in rows])
    ax.set_xlabel("CUDA - MR-linear success (95 % t-interval over seeds)")
    ax.legend(loc="lower right", fontsize=8)
    bx.axhline(0.0, color="black", lw=0.8)
    bx.set_xlabel("share of successful episodes in the data")
    bx.set_ylabel("CUDA - MR-linear")
    if bx.collections:
        bx.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scripted", type=Path, required=True, help="the scripted grid's results.csv")
    parser.add_argument("--lire", type=Path, required=True, help="the LiRE-style grid's results.csv")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds to use (default: all)")
    parser.add_argument("--scripted-data", type=Path, default=None, help="dataset_quality.py --csv of the scripted data")
    parser.add_argument("--lire-data", type=Path, default=None, help="lire_buffers.py's CSV")
    parser.add_argument("--bootstrap-reps", type=int, default=DEFAULT_REPS)
    parser.add_argument("--out", type=Path, default=None, help="markdown file (default: print)")
    parser.add_argument("--figure", type=Path, default=None, help="PNG of the per-task gains")
    args = parser.parse_args(argv)
    try:
        if args.bootstrap_reps < 1:
            raise ValueError(f"--bootstrap-reps must be >= 1, got {args.bootstrap_reps}")
        columns = ["env", "method", "seed", "success_rate"]
        grids = {"scripted": grid_scores(read_csv(args.scripted, columns, "--scripted"), args.seeds),
                 "lire": grid_scores(read_csv(args.lire, columns, "--lire"), args.seeds)}  # fmt: skip
        shares = {"scripted": scripted_shares(args.scripted_data),
                  "lire": {e: s for e, (s, _) in lire_shares(args.lire_data).items()}}  # fmt: skip
        if not [e for e in grids["lire"] if e in grids["scripted"]]:
            raise ValueError(f"no task has runs on both grids ({args.scripted}, {args.lire})")
        result = compute(grids, shares, args.bootstrap_reps, BOOTSTRAP_SEED)
    except ValueError as exc:
        print(f"data_kind.py: error: {exc}", file=sys.stderr)
        return 2
    command = "python benchmarks/analysis/data_kind.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = to_markdown(result, command)
    if args.out is None:
        print(text)
    else:
        with atomic_path(args.out) as tmp:
            tmp.write_text(text)
    if args.figure is not None:
        plot(result, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
