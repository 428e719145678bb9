"""Pearson correlation of each benchmark run's learned reward with the ground-truth reward (the paper's Table 12).

For every finished run of a ``zoo/benchmark.py`` output folder that saved a reward model (``reward_model.pt``:
MR-linear, MR-exp, PT, OPRL), relabels the run's own dataset (as ``config.yml`` resolves it, from the
``$SB3_PREF_DATA`` cache) with that model and correlates the per-step rewards with the GT rewards over all
episodes. It also gives how well the learned return ranks the successful episodes first (the success fraction of
the 10 % of episodes with the highest learned return, and the correlation of learned return with success;
``OfflineDataset.return_success_figures``, the dataset card's figures for the GT return), and the reward's shape:
its spread and 95th percentile, and the mean standardised reward of the steps flagged successful and of the steps
of failing episodes (how far the reward lifts success above everything else, in the reward's own standard
deviations), the mean Pearson within an episode (how well the reward orders the steps of one episode, whatever
its level against other episodes), and, for an ensemble, how far its members disagree (the mean over steps of
their standard deviation). Writes ``<out>/reward_correlation.csv`` (or ``--results``) and prints mean +/- std
over seeds per task and method.

    python benchmarks/analysis/reward_correlation.py --out logs/benchmark-other
    python benchmarks/analysis/reward_correlation.py --out logs/benchmark/grid --envs sweep dial-turn --results shape.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.pt import PTReward
from sb3_pref.reward.relabel import _checked, correlation, relabel
from sb3_pref.utils import atomic_path
from sb3_pref.zoo.enjoy import run_config, run_dataset, run_dataset_key


def finished_runs(out: Path) -> list[tuple[str, str, int, Path]]:
    """(env, method, seed, run folder) of every run under ``<out>/runs`` (``zoo/benchmark.py --out``), or under
    ``<out>`` itself when it has no ``runs`` folder (``benchmarks/analysis/cuda_wrong_pairs.py --out``), with a summary and a
    reward model."""
    runs = []
    root = out / "runs" if (out / "runs").is_dir() else out
    for summary in sorted(root.glob("*/*/seed_*/*/*/summary.json")):
        run = summary.parent
        if (run / "reward_model.pt").exists():
            seed_dir = run.parent.parent
            runs.append((seed_dir.parent.parent.name, seed_dir.parent.name, int(seed_dir.name.split("_")[1]), run))
    return runs


def reward_shape(dataset, rewards: np.ndarray) -> dict[str, float]:
    """Spread and 95th percentile of the per-step ``rewards``, and their mean z-score over the steps flagged
    successful and over the steps of failing episodes."""
    r = np.asarray(rewards, dtype=np.float64)
    z = (r - r.mean()) / r.std() if r.std() > 0 else np.zeros_like(r)
    success_step = dataset.successes.astype(bool)
    failing_step = ~np.repeat(dataset.episode_successes, dataset.episode_lengths)
    return {
        "reward_std": float(r.std()), "reward_p95": float(np.percentile(r, 95)),
        "z_success_steps": float(z[success_step].mean()) if success_step.any() else float("nan"),
        "z_failing_episodes": float(z[failing_step].mean()) if failing_step.any() else float("nan"),
    }  # fmt: skip


def within_episode_pearson(dataset, rewards: np.ndarray) -> float:
    """Mean over episodes of the Pearson of ``rewards`` with the GT rewards inside the episode (episodes where
    either is constant are left out; NaN if every one is)."""
    ep = np.repeat(np.arange(len(dataset.episode_lengths)), dataset.episode_lengths)
    n = np.asarray(dataset.episode_lengths, dtype=np.float64)

    def centred(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return x - (np.bincount(ep, x) / n)[ep]

    a, b = centred(rewards), centred(dataset.rewards)
    cov, var_a, var_b = np.bincount(ep, a * b), np.bincount(ep, a * a), np.bincount(ep, b * b)
    ok = (var_a > 0) & (var_b > 0)
    return float(np.mean(cov[ok] / np.sqrt(var_a[ok] * var_b[ok]))) if ok.any() else float("nan")


def member_std(dataset, model) -> float:
    """Mean over steps of the ensemble members' standard deviation (NaN for a model without members)."""
    return scores(dataset, model)[1] if isinstance(model, RewardEnsemble) else float("nan")


def scores(dataset, model) -> tuple[np.ndarray, float]:
    """The learned reward of every row (``relabel``'s, to the bit) and ``member_std``, predicting each row once.

    An ensemble's members are predicted once and averaged here; ``relabel`` would predict them all again for their
    mean. Its 65,536-row batches are whole multiples of ``predict_members``' batches, so the sums are the same."""
    if not isinstance(model, RewardEnsemble):
        return relabel(dataset, model), float("nan")
    members = model.predict_members(dataset.observations, dataset.actions)
    return _checked(members.mean(axis=0), len(dataset)), float(members.astype(np.float64).std(0).mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="a zoo/benchmark.py output folder")
    parser.add_argument("--envs", nargs="+", help="only these tasks (default: every task under --out)")
    parser.add_argument("--results", type=Path, help="the CSV written (default: <out>/reward_correlation.csv)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    results = args.results or out / "reward_correlation.csv"
    runs = [run for run in finished_runs(out) if args.envs is None or run[0] in args.envs]
    if not runs:
        which = "" if args.envs is None else f" of {' '.join(args.envs)}"
        print(f"reward_correlation.py: error: no finished run{which} with a reward_model.pt under {out}",
              file=sys.stderr)  # fmt: skip
        return 2
    datasets: dict[tuple, object] = {}
    rows = []
    for env, method, seed, run in runs:
        config = run_config(run)
        key = run_dataset_key(config)
        if key not in datasets:
            datasets[key] = run_dataset(config)
        kind = config["reward"].get("model", "mr-linear")
        model = (PTReward if kind == "pt" else RewardEnsemble).load(run / "reward_model.pt", device="cpu")
        rewards, spread = scores(datasets[key], model)  # once: pearson(dataset, model) would predict every row again
        r = correlation(rewards, datasets[key].rewards)
        ranks = datasets[key].return_success_figures(rewards=rewards)
        rows.append({"env": env, "method": method, "seed": seed, "reward_model": kind, "pearson": r, **ranks,
                     **reward_shape(datasets[key], rewards),
                     "within_episode_pearson": within_episode_pearson(datasets[key], rewards),
                     "member_std": spread, "run": str(run)})  # fmt: skip
        print(f"{env} {method} seed {seed}: Pearson {r:.3f}, success among the top 10 % learned returns "
              f"{ranks['success_among_top_returns']:.2f}", flush=True)  # fmt: skip
    table = pd.DataFrame(rows)
    with atomic_path(results) as tmp:
        table.to_csv(tmp, index=False)
    columns = ["pearson", "success_among_top_returns", "return_success_correlation", "reward_std", "reward_p95",
               "z_success_steps", "within_episode_pearson", "member_std"]  # fmt: skip
    summary = table.groupby(["env", "method"])[columns].agg(["mean", "std"]).round(3)
    print(summary.to_string())
    print(f"-> {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
