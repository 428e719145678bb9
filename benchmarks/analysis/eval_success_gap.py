"""Is a gap between a run's in-training success and its final success the policy or the episodes? Replays the run's
final model on more episodes of both evaluations' seed sequences (episode i is reset with seed + 1000 + i during
training, seed + 2000 + i at the end: docs/zoo.md#evaluation).

    python benchmarks/analysis/eval_success_gap.py --runs logs/benchmark/grid/runs/dial-turn/gt/seed_1/iql/dial-turn_1 \\
        --episodes 100 --results benchmarks/results/eval_episodes.csv

One row per run and sequence: the first ``n`` episodes (``n`` = the run's ``eval.eval_episodes`` during training,
its final episode count at the end) as recorded and as replayed (``recorded_matches``: the replay reproduces the
run's last in-training evaluation or its summary.json), then the replay's success and mean return over the episodes
after those ``n`` and over all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.envs.make import EnvRecipe
from sb3_pref.evaluation import Evaluator
from sb3_pref.utils import atomic_path
from sb3_pref.zoo.enjoy import load_run
from sb3_pref.zoo.run_folder import eval_seeds


def recorded(run: Path, summary: dict) -> dict[str, tuple[int, float | None, float]]:
    """``{"training" | "final": (episodes, success rate, mean return)}`` as the run recorded them: its last
    in-training evaluation (when taken at the run's last step) and its summary.json."""
    out = {"final": (int(summary["n_eval_episodes"]), summary.get("success_rate"), float(summary["mean_return"]))}
    evaluations = run / "evaluations.npz"
    if evaluations.exists():
        with np.load(evaluations) as npz:
            if len(npz["timesteps"]) and int(npz["timesteps"][-1]) == int(summary["n_timesteps"]):
                successes = npz["successes"][-1] if "successes" in npz else None
                out["training"] = (len(npz["results"][-1]), None if successes is None else float(np.mean(successes)),
                                   float(np.mean(npz["results"][-1])))  # fmt: skip
    return out


def replay(run: Path, n_episodes: int) -> list[dict]:
    """The rows of one run: its final model replayed on ``n_episodes`` of each evaluation's seed sequence."""
    summary = json.loads((run / "summary.json").read_text())
    model, config = load_run(run, device="cpu")
    seed, env = int(config["seed"]), config["env"]
    counts = {"training": int(config["eval"]["eval_episodes"]), "final": int(summary["n_eval_episodes"])}
    records = recorded(run, summary)
    rows = []
    first = dict(zip(("training", "final"), eval_seeds(seed, config["eval"].get("seed_scheme", "shifted")), strict=True))
    with Evaluator(EnvRecipe(env, first["training"], config.get("env_kwargs") or {})) as evaluator:
        for which in ("training", "final"):
            n = counts[which]
            scores = evaluator.evaluate(model, n_episodes=max(n_episodes, n), seed=first[which])
            success = np.asarray(scores["episode_successes"], dtype=float)
            returns = np.asarray(scores["episode_returns"], dtype=float)
            n_rec, success_rec, return_rec = records.get(which, (n, None, float("nan")))
            rows.append({
                "env": env, "reward": summary["reward"], "augment": summary["augment"], "seed": seed,
                "episodes": which, "first_seed": first[which], "n": n,
                "recorded_success": success_rec, "replayed_success": success[:n].mean(),
                "recorded_return": return_rec, "replayed_return": returns[:n].mean(),
                "recorded_matches": n_rec == n and bool(np.isclose(returns[:n].mean(), return_rec, rtol=1e-6)),
                "later_success": success[n:].mean() if len(success) > n else float("nan"),
                "all_success": success.mean(), "all_return": returns.mean(), "n_replayed": len(success),
                "run": str(run),
            })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True, type=Path, help="finished zoo run folders")
    parser.add_argument("--episodes", type=int, default=100, help="episodes replayed of each sequence (default 100)")
    parser.add_argument("--results", type=Path, help="write the rows to this CSV (replacing the rows of these runs)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    for run in args.runs:
        if not (run / "summary.json").exists():
            print(f"eval_success_gap.py: error: {run / 'summary.json'}: no such file (not a finished zoo run)",
                  file=sys.stderr)  # fmt: skip
            return 2
    rows = [row for run in args.runs for row in replay(run, args.episodes)]
    table = pd.DataFrame(rows)
    shown = table.drop(columns=["recorded_return", "replayed_return", "run"])
    print(shown.to_string(index=False, float_format="%.3f"))
    if args.results:
        if args.results.exists():
            old = pd.read_csv(args.results)
            old = old[~old.run.isin(table.run)]
            table = pd.concat([old, table], ignore_index=True)
        with atomic_path(args.results) as tmp:
            table.to_csv(tmp, index=False)
        print(f"-> {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
