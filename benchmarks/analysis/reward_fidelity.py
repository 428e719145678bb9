"""Why MR-linear trailed MR-exp in the reduced grids: reward-model fits on each task's 500 labeled pairs.

For each task and seed, the grid's dataset and labels (``data.seed`` 0, ``feedback.seed`` 0: 500 random pairs of
the training split, scripted teacher), then a 3-member MR ensemble per variant:

- ``kind``: ``linear`` (the paper's reward function, 1 + tanh, P = R2 / (R1 + R2)) or ``exp`` (its score function);
- ``n_epochs``: 10 (what ``iql_cpu_grid.yml`` gave every reward model, also the un-augmented baselines) or 200
  (the paper's);
- ``normalize_obs``: off (the CUDA paper) or on (LiRE standardises the states its reward models see), for
  MR-linear at 200 epochs.

Each fit records its gradient steps, held-out accuracy on 500 validation-split pairs labeled by the same teacher
(ties excluded), the Pearson correlation of the per-step reward with the ground truth over every transition (the
paper's Table 12), and the learned reward's range and spread. One CSV row per fit; a row already in the CSV is
skipped, so an interrupted study resumes. ``--summary`` prints the mean ± std over seeds.

    python benchmarks/analysis/reward_fidelity.py --envs button-press-topdown dial-turn box-close --seeds 0 1 2 \\
        --out benchmarks/results/reward_fidelity.csv
    python benchmarks/analysis/reward_fidelity.py --out benchmarks/results/reward_fidelity.csv --summary
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

VARIANTS = [  # (kind, n_epochs, normalize_obs)
    ("linear", 10, False),
    ("linear", 200, False),
    ("linear", 200, True),
    ("exp", 10, False),
    ("exp", 200, False),
]
KEYS = ["env", "seed", "kind", "n_epochs", "normalize_obs"]


def fit_row(env: str, seed: int, kind: str, n_epochs: int, normalize_obs: bool, data: dict) -> dict:
    from sb3_pref.reward import RewardEnsemble
    from sb3_pref.reward.relabel import pearson

    ds, train, val = data["dataset"], data["train"], data["val"]
    t0 = time.perf_counter()
    model = RewardEnsemble(kind=kind, n_members=3, n_epochs=n_epochs, normalize_obs=normalize_obs, random_state=seed,
                           precision="fp32").fit(train)  # fmt: skip
    seconds = time.perf_counter() - t0
    r = model.predict(ds.observations, ds.actions)
    lo, hi = (0.0, 2.0) if kind == "linear" else (-1.0, 1.0)
    return {
        "env": env, "seed": seed, "kind": kind, "n_epochs": n_epochs, "normalize_obs": normalize_obs,
        "gradient_steps": n_epochs * -(-len(train) // model.batch_size),
        "train_accuracy": model.score(train), "val_accuracy": model.score(val), "pearson": pearson(ds, model),
        "reward_min": float(r.min()), "reward_max": float(r.max()), "reward_std": float(r.std()),
        "saturated": float(np.mean((r < lo + 0.02) | (r > hi - 0.02))),
        "best_epoch": float(np.mean(model.best_epoch_)), "seconds": seconds,
    }  # fmt: skip


def load_task(env: str) -> dict:
    from sb3_pref import pipeline as pl
    from sb3_pref.data.teacher import ScriptedTeacher
    from sb3_pref.label.select import random_pairs

    ds = pl.load_dataset(env)
    train = pl.stages.label_preferences(ds, 500, 25, 0)
    val = ScriptedTeacher().label(ds, tuple(random_pairs(ds, 500, 25, "val", rng=1).T), 25)
    return {"dataset": ds, "train": train, "val": val}


def summary(table: pd.DataFrame) -> pd.DataFrame:
    cols = ["val_accuracy", "pearson", "reward_std", "saturated", "reward_min", "reward_max", "seconds"]
    g = table.groupby(["env", "kind", "n_epochs", "normalize_obs"])[cols]
    mean, std, n = g.mean(), g.std(ddof=0), g.size()
    out = mean.round(3).astype(str) + " ± " + std.round(3).astype(str)
    out["seconds"] = mean["seconds"].round(1).astype(str)
    out["n"] = n
    return out.reset_index()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["button-press-topdown", "dial-turn", "box-close"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", default="benchmarks/results/reward_fidelity.csv")
    parser.add_argument("--summary", action="store_true", help="only print the summary of --out")
    args = parser.parse_args(argv)
    out = Path(args.out)
    table = pd.read_csv(out) if out.exists() else pd.DataFrame(columns=KEYS)
    if args.summary:
        if table.empty:
            print(f"reward_fidelity.py: error: {out}: no rows", file=sys.stderr)
            return 2
        print(summary(table).to_markdown(index=False))
        return 0
    done = {tuple(row) for row in table[KEYS].astype(str).itertuples(index=False)}
    for env in args.envs:
        data = None
        for seed in args.seeds:
            for kind, n_epochs, normalize_obs in VARIANTS:
                if (env, str(seed), kind, str(n_epochs), str(normalize_obs)) in done:
                    continue
                data = data or load_task(env)
                row = fit_row(env, seed, kind, n_epochs, normalize_obs, data)
                print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
                table = pd.concat([table, pd.DataFrame([row])], ignore_index=True) if len(table) else pd.DataFrame([row])
                out.parent.mkdir(parents=True, exist_ok=True)
                tmp = out.with_suffix(".tmp")
                table.to_csv(tmp, index=False)
                tmp.replace(out)
    print(summary(table).to_markdown(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
