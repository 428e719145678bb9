"""Pearson correlation of each benchmark run's learned reward with the ground-truth reward (the paper's Table 12).

For every finished run of a ``zoo/benchmark.py`` output folder that saved a reward model (``reward_model.pt``:
MR-linear, MR-exp, PT, OPRL), relabels the run's own dataset (as ``config.yml`` resolves it, from the
``$SB3_PREF_DATA`` cache) with that model and correlates the per-step rewards with the GT rewards over all
episodes. It also gives how well the learned return ranks the successful episodes first (the success fraction of
the 10 % of episodes with the highest learned return, and the correlation of learned return with success;
``OfflineDataset.return_success_figures``, the dataset card's figures for the GT return). Writes
``<out>/reward_correlation.csv`` and prints mean +/- std over seeds per task and method.

    python benchmarks/reward_correlation.py --out logs/benchmark-other
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
import yaml

from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.pt import PTReward
from sb3_pref.reward.relabel import pearson, relabel
from sb3_pref.utils import atomic_path
from sb3_pref.zoo.enjoy import run_dataset


def finished_runs(out: Path) -> list[tuple[str, str, int, Path]]:
    """(env, method, seed, run folder) of every run under ``<out>/runs`` with a summary and a reward model."""
    runs = []
    for summary in sorted(out.glob("runs/*/*/seed_*/*/*/summary.json")):
        run = summary.parent
        if (run / "reward_model.pt").exists():
            seed_dir = run.parent.parent
            runs.append((seed_dir.parent.parent.name, seed_dir.parent.name, int(seed_dir.name.split("_")[1]), run))
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="a zoo/benchmark.py output folder")
    args = parser.parse_args(argv)
    out = Path(args.out)
    runs = finished_runs(out)
    if not runs:
        print(f"reward_correlation.py: error: no finished run with a reward_model.pt under {out / 'runs'}", file=sys.stderr)
        return 2
    datasets: dict[tuple, object] = {}
    rows = []
    for env, method, seed, run in runs:
        config = yaml.safe_load((run / "config.yml").read_text())
        key = (env, config.get("dataset"), repr(config.get("data")))
        if key not in datasets:
            datasets[key] = run_dataset(config)
        kind = config["reward"].get("model", "mr-linear")
        model = (PTReward if kind == "pt" else RewardEnsemble).load(run / "reward_model.pt", device="cpu")
        r = pearson(datasets[key], model)
        ranks = datasets[key].return_success_figures(rewards=relabel(datasets[key], model))
        rows.append({"env": env, "method": method, "seed": seed, "reward_model": kind, "pearson": r, **ranks,
                     "run": str(run)})  # fmt: skip
        print(f"{env} {method} seed {seed}: Pearson {r:.3f}, success among the top 10 % learned returns "
              f"{ranks['success_among_top_returns']:.2f}", flush=True)  # fmt: skip
    table = pd.DataFrame(rows)
    with atomic_path(out / "reward_correlation.csv") as tmp:
        table.to_csv(tmp, index=False)
    columns = ["pearson", "success_among_top_returns", "return_success_correlation"]
    summary = table.groupby(["env", "method"])[columns].agg(["mean", "std"]).round(3)
    print(summary.to_string())
    print(f"-> {out / 'reward_correlation.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
