"""IQL on a reward that is zero everywhere: what a run gets from the dataset alone.

A learned reward collapsed towards its lower bound (MR-linear's failure mode, docs/benchmark.md part 1) leaves
IQL almost no signal: every advantage is about 0 and its weights exp(beta * A) about 1, so the policy clones the
whole mixed dataset. This script measures that floor on the grid's own setting: each task's dataset (as a grid
run's ``config.yml`` resolves it) is copied with every reward set to 0, and ``sb3_pref.commands.train`` trains the
grid's IQL on it (``--reward gt``: the dataset's reward, here zero; ``-conf iql_grid``, the same seed, the same
evaluation episodes). A collapsed learned reward whose success equals this floor did nothing for its run.

    python benchmarks/analysis/zero_reward.py --grid logs/benchmark/grid --envs lever-pull sweep-into --seeds 1 \\
        --out logs/benchmark/zero_reward --results benchmarks/results/zero_reward.csv
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.enjoy import run_config, run_dataset

TRAIN = [sys.executable, "-m", "sb3_pref.commands.train"]


def zeroed(dataset):
    """The same dataset with every reward 0 (float32, the dataset's own dtype kept)."""
    return dataclasses.replace(dataset, rewards=np.zeros_like(dataset.rewards))


def grid_run(grid: Path, env: str, seed: int) -> Path:
    """A finished GT run folder of the grid for ``env`` and ``seed`` (its config.yml names the dataset)."""
    runs = sorted((grid / "runs" / env / "gt" / f"seed_{seed}").glob("iql/*/config.yml"))
    if not runs:
        raise FileNotFoundError(f"no GT run of {env} seed {seed} under {grid / 'runs'} (its config.yml names the dataset)")
    return runs[-1].parent


def command(env: str, seed: int, dataset: Path, folder: Path, conf: str) -> list[str]:
    return [*TRAIN, "--algo", "iql", "--env", env, "--seed", str(seed), "-f", str(folder), "--augment", "none",
            "--reward", "gt", "--dataset", str(dataset), "-conf", conf]  # fmt: skip


def finished_summary(folder: Path) -> dict | None:
    found = sorted(folder.glob("iql/*/summary.json"))
    return json.loads(found[-1].read_text()) if found else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=Path, required=True, help="a zoo/benchmark.py output folder with GT runs")
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[1])
    parser.add_argument("--out", type=Path, required=True, help="where the zeroed datasets and the runs go")
    parser.add_argument("--results", type=Path, required=True, help="the CSV written (one row per task and seed)")
    parser.add_argument("--conf", default="iql_grid", help="the IQL hyperparameters (default: the grid's)")
    args = parser.parse_args(argv)
    try:  # every task's source run is found before anything is written or trained
        sources = {(env, seed): grid_run(args.grid, env, seed) for env in args.envs for seed in args.seeds}
    except FileNotFoundError as exc:
        print(f"zero_reward.py: error: {exc}", file=sys.stderr)
        return 2
    rows = []
    for (env, seed), source in sources.items():
        folder = args.out / "runs" / env / f"seed_{seed}"
        summary = finished_summary(folder)
        if summary is None:  # a finished run is kept, so a rerun only trains what is missing
            data = args.out / "datasets" / f"{env}.npz"
            if not data.exists():
                data.parent.mkdir(parents=True, exist_ok=True)
                zeroed(run_dataset(run_config(source))).save(data)
            folder.mkdir(parents=True, exist_ok=True)
            with open(folder / "train.log", "a") as log:
                rc = subprocess.run(command(env, seed, data, folder, args.conf), stdout=log,
                                    stderr=subprocess.STDOUT).returncode  # fmt: skip
            summary = finished_summary(folder)
            if rc != 0 or summary is None:
                print(f"zero_reward.py: error: the {env} seed {seed} run failed (exit {rc}); see {folder / 'train.log'}",
                      file=sys.stderr)  # fmt: skip
                return 1
        rows.append({"env": env, "seed": seed, "success_rate": summary["success_rate"],
                     "mean_return": summary.get("mean_return"), "run": str(folder)})  # fmt: skip
        print(f"{env} seed {seed}: success {summary['success_rate']:.2f} on a zero reward", flush=True)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.results) as tmp:
        pd.DataFrame(rows).to_csv(tmp, index=False)
    print(f"-> {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
