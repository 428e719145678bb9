"""Tables and figures of the checks that fixed the grid's settings (docs/benchmark.md), from committed results.

- the MR-linear check: success per variant (``docs/benchmark/mr_linear/<variant>/results.csv``), with the paired
  difference to ``e10-raw`` over the seeds both finished -> ``docs/figures/mr_linear_variants.png``;
- the reward fits (``benchmarks/results/reward_fidelity.csv``): Pearson and reward range per variant;
- the budget: the GT reward's learning curves (``docs/benchmark/budget/runs/<env>/gt/seed_*/evaluations.npz``)
  -> ``docs/figures/gt_budget.png``;
- the SURF threshold (``benchmarks/results/surf_threshold.csv``): KL and agreement against tau, with the paper's
  Table 8 / 10 values -> ``docs/figures/surf_threshold.png`` (the tasks with a sweep), and Tables 8 / 10 on every
  task at tau 0.999 beside the paper's.

    python benchmarks/analysis/plot_grid_setup.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sb3_pref.zoo import paper
from sb3_pref.zoo.stats import _t_interval

ROOT = Path(__file__).resolve().parents[2]
VARIANTS = {  # folder -> label
    "e10-raw": "10 epochs, raw [0, 2]",
    "e10-minmax": "10 epochs, min-max [0, 1]",
    "e200-raw": "200 epochs, raw [0, 2]",
    "e200-minmax": "200 epochs, min-max [0, 1]",
    "e200-std": "200 epochs, raw, standardised states",
    "exp-e200": "MR-exp instead, 200 epochs, raw [-1, 1]",
}
SHORT = dict(zip(VARIANTS.values(), ["10 epochs\nraw", "10 epochs\nmin-max", "200 epochs\nraw", "200 epochs\nmin-max",
                                      "200 epochs\nstd. states", "MR-exp\n200 epochs"], strict=True))


def mean_std(x: pd.Series) -> str:
    return f"{x.mean():.2f} ± {x.std(ddof=0):.2f} (n={len(x)})"


def paired(a: pd.Series, b: pd.Series) -> str:
    """Mean difference a - b over the seeds both have, with a 95 % t-interval."""
    both = a.index.intersection(b.index)
    d = (a[both] - b[both]).to_numpy(float)
    if len(d) < 2:
        return "-"
    lo, hi = _t_interval(d)
    return f"{d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}]"


def mr_linear_table(base: Path, fig: Path) -> str:
    rows, series = [], {}
    for v in VARIANTS:
        csv = base / v / "results.csv"
        if csv.exists():
            t = pd.read_csv(csv)
            for env, g in t.groupby("env"):
                series[(env, v)] = g.set_index("seed")["success_rate"]
    if not series:
        return "(no MR-linear runs yet)"
    envs = sorted({e for e, _ in series})
    lines = ["| variant | " + " | ".join(f"{e} success | paired diff. to e10-raw" for e in envs) + " |",
             "|---|" + "---|---|" * len(envs)]  # fmt: skip
    for v, label in VARIANTS.items():
        cells = []
        for e in envs:
            s = series.get((e, v))
            ref = series.get((e, "e10-raw"))
            cells += [mean_std(s) if s is not None else "-",
                      paired(s, ref) if s is not None and ref is not None and v != "e10-raw" else "-"]  # fmt: skip
            if s is not None:
                rows += [{"env": e, "variant": label, "seed": k, "success": x} for k, x in s.items()]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    df = pd.DataFrame(rows)
    f, axes = plt.subplots(1, len(envs), figsize=(6.4 * len(envs), 3.6), squeeze=False)
    for ax, e in zip(axes[0], envs, strict=True):
        d = df[df.env == e]
        labels = [lab for lab in VARIANTS.values() if lab in set(d.variant)]
        for i, lab in enumerate(labels):
            y = d[d.variant == lab].success.to_numpy()
            color = "C3" if "MR-exp" in lab else "C1" if "min-max" in lab else "C2" if "standardised" in lab else "C0"
            ax.bar(i, y.mean(), color=color, alpha=0.6)
            ax.scatter(np.full(len(y), i) + np.linspace(-0.12, 0.12, len(y)), y, color="k", s=14, zorder=3)
        ax.set_xticks(range(len(labels)), [SHORT[lab] for lab in labels], fontsize=8)
        gt = pd.read_csv(ROOT / "docs" / "benchmark" / "results.csv")
        gt = gt[(gt.env == e) & (gt.method == "gt") & (gt.n_timesteps == 10000)].success_rate
        if len(gt):
            ax.axhline(gt.mean(), color="k", ls="--", lw=1, label=f"GT reward, same budget ({gt.mean():.2f}, n={len(gt)})")
            ax.legend(fontsize=7, loc="center right")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate (50 episodes)")
        ax.set_title(f"{e}: MR-linear variants and MR-exp, IQL 10k steps")
    f.tight_layout()
    f.savefig(fig, dpi=110)
    plt.close(f)
    return "\n".join(lines)


def fidelity_table(csv: Path) -> str:
    if not csv.exists():
        return "(no reward fits yet)"
    t = pd.read_csv(csv)
    cols = {"val_accuracy": "val. accuracy", "pearson": "Pearson with GT", "reward_max": "max r", "reward_std": "std r",
            "saturated": "share of steps at a bound"}  # fmt: skip
    g = t.groupby(["env", "kind", "n_epochs", "normalize_obs"], sort=False)
    lines = ["| task | model | epochs (gradient steps) | standardised states | " + " | ".join(cols.values()) + " | seeds |",
             "|---|---|---|---|" + "---|" * len(cols) + "---|"]  # fmt: skip
    for (env, kind, ep, std), d in g:
        cells = [f"{d[c].mean():.3g} ± {d[c].std(ddof=0):.2g}" for c in cols]
        lines.append(f"| {env} | MR-{kind} | {ep} ({int(d.gradient_steps.iloc[0])}) | {'yes' if std else 'no'} | "
                     + " | ".join(cells) + f" | {len(d)} |")  # fmt: skip
    return "\n".join(lines)


def budget_figure(base: Path, fig: Path) -> str:
    runs = sorted(base.glob("runs/*/gt/seed_*/evaluations.npz"))
    if not runs:
        return "(no GT budget runs yet)"
    by_env: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for path in runs:
        d = np.load(path)
        by_env.setdefault(path.parts[-4], []).append((d["timesteps"], d["successes"].mean(1)))
        n_episodes = d["successes"].shape[1]
    f, ax = plt.subplots(figsize=(6.5, 3.8))
    marks = (10, 20, 50, 100, 150, 200, 250, 300)
    lines = ["| task | seeds | " + " | ".join(f"{k}k" for k in marks) + " |", "|---|---|" + "---|" * len(marks)]
    windows = [(0, 50), (50, 100), (100, 150), (150, 200), (200, 250), (250, 300)]
    pooled = ["", "Pooled over the evaluations in each window of steps (all seeds; ± binomial s.e. of the pooled "
              "episodes), then the final evaluation's success (its own episodes, mean over seeds) and the paper's GT:",
              "", "| task | " + " | ".join(f"({a}k, {b}k]" for a, b in windows) + " | final, at the last step | paper GT |",
              "|---|" + "---|" * (len(windows) + 2)]  # fmt: skip
    for i, (env, curves) in enumerate(sorted(by_env.items())):
        n = min(len(t) for t, _ in curves)
        steps = curves[0][0][:n]
        ys = np.stack([y[:n] for _, y in curves])
        ax.plot(steps, ys.mean(0), marker="o", ms=3, color=f"C{i}", label=f"{env} (n={len(curves)})")
        # a band of ± 1 std over seeds; with one seed, ± 1 binomial standard error of the evaluation itself
        band = ys.std(0) if len(curves) > 1 else np.sqrt(ys[0] * (1 - ys[0]) / n_episodes)
        ax.fill_between(steps, ys.mean(0) - band, ys.mean(0) + band, color=f"C{i}", alpha=0.2)
        cells = []
        for k in marks:
            j = np.where(steps == k * 1000)[0]
            cells.append(f"{ys[:, j[0]].mean():.2f}" if len(j) else "-")
        lines.append(f"| {env} | {len(curves)} | " + " | ".join(cells) + " |")
        cells = []
        for a, b in windows:
            inside = (steps > a * 1000) & (steps <= b * 1000)
            if not inside.any():
                cells.append("-")
                continue
            p, n_eps = ys[:, inside].mean(), ys[:, inside].size * n_episodes
            cells.append(f"{p:.2f} ± {np.sqrt(p * (1 - p) / n_eps):.2f}")
        summaries = sorted((base / "runs" / env / "gt").glob("seed_*/summary.json"))
        finals = [json.loads(f.read_text())["success_rate"] for f in summaries]
        paper_gt = paper.paper_value(paper.TABLE2, "gt", env)
        cells += [f"{np.mean(finals):.2f} (n={len(finals)})" if finals else "-",
                  "-" if paper_gt is None else f"{paper_gt[0]:.2f}"]  # fmt: skip
        pooled.append(f"| {env} | " + " | ".join(cells) + " |")
    ax.set_xlabel("IQL gradient steps")
    ax.set_ylabel("success rate (25 episodes)")
    ax.set_ylim(0, 1.05)
    ax.set_title("GT reward: success vs IQL steps (band: ± 1 std over seeds; one seed: binomial s.e.)", fontsize=9)
    ax.legend(fontsize=8)
    f.tight_layout()
    f.savefig(fig, dpi=110)
    plt.close(f)
    return "\n".join(lines + pooled)


def surf_figure(csv: Path, fig: Path) -> str:
    if not csv.exists():
        return "(no SURF threshold rows yet)"
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from surf_threshold import PAPER

    t = pd.read_csv(csv)
    swept = t[t.method == "confidence"].groupby("env")["tau"].nunique()
    envs = sorted(swept.index[swept > 1])  # the tasks with a threshold sweep; the others are in tables_8_10
    if not envs:
        return "(no threshold sweep yet)"
    f, axes = plt.subplots(2, len(envs), figsize=(4.6 * len(envs), 6), squeeze=False)
    lines = ["| task | method | tau | pairs | shortfall | agreement | KL |", "|---|---|---|---|---|---|---|"]
    for c, env in enumerate(envs):
        d = t[t.env == env]
        reference = PAPER.get(env)
        for r, metric in enumerate(("kl", "agreement")):
            ax = axes[r][c]
            for j, (m, lab) in enumerate((("confidence", "CS"), ("bucket_confidence", "BS+CS"))):
                g = d[d.method == m].groupby("tau")[metric].mean()
                ax.plot(g.index, g.to_numpy(), marker="o", color=f"C{j}", label=f"ours {lab}")
                if reference:
                    ax.axhline(reference[metric][j], color=f"C{j}", ls=":", label=f"paper {lab}")
            cuda = d[d.method == "cuda"][metric].mean()
            ax.axhline(cuda, color="C2", ls="--", label="ours CUDA (z 3.1)")
            ax.set_xscale("logit")
            ax.set_xlabel("tau")
            ax.set_ylabel(metric)
            if metric == "kl":
                ax.set_yscale("log")
            ax.set_title(env)
            ax.legend(fontsize=7)
        order = {"cuda": 0, "uncertainty": 1, "confidence": 2, "bucket_confidence": 3}
        groups = sorted(d.groupby(["method", "tau"], dropna=False), key=lambda kv: (order[kv[0][0]], kv[0][1]))
        for (m, tau), g in groups:
            lines.append(f"| {env} | {m} | {'-' if pd.isna(tau) else tau} | {g.n_pairs.mean():.0f} | "
                         f"{g.shortfall.mean():.0f} | {g.agreement.mean():.3f} | {g.kl.mean():.4f} |")  # fmt: skip
    f.tight_layout()
    f.savefig(fig, dpi=110)
    plt.close(f)
    return "\n".join(lines)


def tables_8_10(csv: Path, tau: float = 0.999) -> str:
    """Tables 8 (KL) and 10 (agreement) on every task in ``csv``: ours at ``tau`` (CS, BS+CS) and z = 3.1 (UF,
    BS+UF), the paper's in brackets; the mean over seeds where there are several."""
    if not csv.exists():
        return "(no SURF threshold rows yet)"
    t = pd.read_csv(csv)
    t = t[t.tau.isna() | np.isclose(t.tau, tau)]
    envs = [e for e in paper.TASKS if e in set(t.env)]
    out = []
    for metric, table, name in (("kl", paper.TABLE8, "KL to random pairs (Table 8)"),
                                ("agreement", paper.TABLE10, "agreement with GT (Table 10)")):  # fmt: skip
        lines = [f"| {name} | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
        for method, label in paper.PAPER_LABELS.items():
            label += " (CUDA)" if method == "cuda" else ""
            cells = []
            for env in envs:
                v = t[(t.env == env) & (t.method == method)][metric]
                ref = paper.paper_value(table, method, env)
                ours = "-" if v.empty else f"{v.mean():.3f}"
                cells.append(ours if ref is None else f"{ours} ({ref:.3f})")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", default=str(ROOT / "docs" / "figures"))
    args = parser.parse_args(argv)
    figs = Path(args.figures)
    figs.mkdir(parents=True, exist_ok=True)
    print("## MR-linear variants (IQL)\n")
    print(mr_linear_table(ROOT / "docs" / "benchmark" / "mr_linear", figs / "mr_linear_variants.png"))
    print("\n## Reward fits on the 500 labeled pairs\n")
    print(fidelity_table(ROOT / "benchmarks" / "results" / "reward_fidelity.csv"))
    print("\n## GT budget curves\n")
    print(budget_figure(ROOT / "docs" / "benchmark" / "budget", figs / "gt_budget.png"))
    print("\n## SURF threshold\n")
    print(surf_figure(ROOT / "benchmarks" / "results" / "surf_threshold.csv", figs / "surf_threshold.png"))
    print("\n## Tables 8 and 10 on every task (tau 0.999, z 3.1)\n")
    print(tables_8_10(ROOT / "benchmarks" / "results" / "surf_threshold.csv"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
