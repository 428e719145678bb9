"""Aggregations over a benchmark's runs beyond the success table: how each run's learned reward correlates with the
ground truth (the paper's Table 12, with the reward's shape), and what a published grid cost in run time.

``reward_correlation(out)`` relabels each run's own dataset with the run's reward model; ``read_grid_runs(grid)``
and ``grid_cost_report(runs)`` read the ``summary.json`` files that ``zoo/benchmark.py --publish`` commits. The
scripts ``benchmarks/analysis/reward_correlation.py`` and ``benchmarks/analysis/grid_cost.py`` print them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.pt import PTReward
from sb3_pref.reward.relabel import _checked, correlation, relabel
from sb3_pref.zoo.enjoy import run_config, run_dataset, run_dataset_key

# the per-run columns summarised over seeds (mean and std per task and method)
CORRELATION_SUMMARY = ["pearson", "success_among_top_returns", "return_success_correlation", "reward_std",
                       "reward_p95", "z_success_steps", "within_episode_pearson", "member_std"]  # fmt: skip


def finished_runs(out: Path) -> list[tuple[str, str, int, Path]]:
    """(env, method, seed, run folder) of every run under ``<out>/runs`` (``zoo/benchmark.py --out``), or under
    ``<out>`` itself when it has no ``runs`` folder (a folder of runs laid out the same way), with a summary and a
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


def reward_correlation(out: str | Path, envs: list[str] | None = None,
                       log: Callable[[str], None] | None = None) -> pd.DataFrame:  # fmt: skip
    """One row per finished run under ``out`` that saved a reward model (``finished_runs``): the Pearson of its
    learned per-step reward with the GT reward over its own dataset (as its ``config.yml`` resolves it), how well the
    learned return ranks successful episodes first, the reward's shape (``reward_shape``), the mean within-episode
    Pearson and, for an ensemble, the members' spread. ``envs`` keeps only those tasks; ``log`` gets one line a run.
    Raises ``ValueError`` naming ``out`` when there is no such run."""
    out = Path(out)
    runs = [run for run in finished_runs(out) if envs is None or run[0] in envs]
    if not runs:
        which = "" if envs is None else f" of {' '.join(envs)}"
        raise ValueError(f"no finished run{which} with a reward_model.pt under {out}")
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
        if log is not None:
            log(f"{env} {method} seed {seed}: Pearson {r:.3f}, success among the top 10 % learned returns "
                f"{ranks['success_among_top_returns']:.2f}")  # fmt: skip
    return pd.DataFrame(rows)


def summarize_correlation(table: pd.DataFrame) -> pd.DataFrame:
    """Mean and std over seeds of ``CORRELATION_SUMMARY`` per task and method, rounded to 3 decimals."""
    return table.groupby(["env", "method"])[CORRELATION_SUMMARY].agg(["mean", "std"]).round(3)


# ---------------------------------------------------------------------- what a published grid cost
# the stages a run summary times (``timings``), in pipeline order
GRID_STAGES = ["score", "reward", "iql", "evaluate"]


def read_grid_runs(grid: str | Path) -> pd.DataFrame:
    """One row per published run of ``grid`` (``runs/<env>/<method>/seed_<s>/summary.json``): method, precision of
    the policy, whether it was resumed, ``total_seconds`` and the seconds of each of ``GRID_STAGES``. Raises
    ``ValueError`` naming the folder or the summary that is not one."""
    grid = Path(grid)
    paths = sorted(grid.glob("runs/*/*/seed_*/summary.json"))
    if not paths:
        raise ValueError(f"{grid}: no runs/<env>/<method>/seed_<s>/summary.json (not a published grid)")
    rows = []
    for path in paths:
        try:
            summary = json.loads(path.read_text())
            seconds = float(summary["total_seconds"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a run summary with total_seconds ({exc})") from None
        timings = summary.get("timings") or {}
        rows.append({"grid": grid.name, "env": path.parts[-4], "method": path.parts[-3],
                     "precision": (summary.get("precision") or {}).get("policy") or "fp32",
                     "resumed": summary.get("resumed_at_step") is not None, "seconds": seconds,
                     **{stage: float(timings.get(stage, 0.0)) for stage in GRID_STAGES}})  # fmt: skip
    return pd.DataFrame(rows)


def grid_cost_report(runs: pd.DataFrame, parallel: int = 2) -> str:
    """Markdown tables of ``read_grid_runs`` rows: per grid and method, the runs, how many trained in fp32 / bf16,
    how many were resumed, the median and summed run time and each stage's summed time; then per grid the summed
    run time and the wall time with ``parallel`` runs at a time. A resumed run's summary times only its last
    segment, so a grid with resumed runs gets lower bounds (``>=``)."""
    if parallel < 1:
        raise ValueError(f"parallel must be at least 1, got {parallel}")
    lines = ["| grid | method | runs | fp32 / bf16 | resumed | median min a run | run hours | "
             + " | ".join(f"{s} h" for s in GRID_STAGES) + " |", "|---" * (7 + len(GRID_STAGES)) + "|"]  # fmt: skip
    for (grid, method), g in runs.groupby(["grid", "method"], sort=False):
        lines.append(_cost_row(grid, method, g))
    at_a_time = "two at a time" if parallel == 2 else f"{parallel} at a time"
    lines += ["", f"| grid | runs | resumed | run hours | wall hours, {at_a_time} |", "|---|---|---|---|---|"]
    for grid, g in runs.groupby("grid", sort=False):
        bound = ">= " if g.resumed.any() else ""
        lines.append(f"| {grid} | {len(g)} | {int(g.resumed.sum())} | {bound}{g.seconds.sum() / 3600:.1f} | "
                     f"{bound}{g.seconds.sum() / 3600 / parallel:.1f} |")  # fmt: skip
    return "\n".join(lines)


def _cost_row(grid: str, method: str, g: pd.DataFrame) -> str:
    fp32 = int((g.precision == "fp32").sum())
    stages = " | ".join(f"{g[s].sum() / 3600:.2f}" for s in GRID_STAGES)
    return (f"| {grid} | {method} | {len(g)} | {fp32} / {len(g) - fp32} | {int(g.resumed.sum())} | "
            f"{g.seconds.median() / 60:.1f} | {g.seconds.sum() / 3600:.2f} | {stages} |")
