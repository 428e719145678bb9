"""fp32 vs bf16 on the same seeds: does mixed precision change what the pipeline learns?

Runs the CUDA pipeline (scripted labels, 7 x MR-exp score models, CUDA, 3 x MR-linear reward models, IQL) through
``zoo/benchmark.py`` once per precision, at the reduced budget of ``zoo/hyperparams/iql_cpu_grid.yml`` (the
setting of docs/benchmark.md), and compares per task and seed:

- the score and reward ensembles' accuracy on 2,000 teacher-labeled pairs of the validation split (episodes
  i % 10 == 4, never used for training);
- CUDA's k, its agreement with the teacher and its KL to random pairs;
- the Pearson correlation of the learned per-step reward with the ground truth over the whole dataset;
- IQL's final success rate (the yml's final evaluation episodes).

Resumable: finished runs are kept (``zoo/benchmark.py`` skips them). Writes ``<out>/parity.csv`` (one row per
task, seed and precision) and ``<out>/parity.md`` (the side-by-side table and the paired differences).

    python benchmarks/speed/precision_parity.py --out logs/parity [--envs box-close dial-turn button-press-topdown]
        [--seeds 0 1 2] [--n-jobs 2] [--params eval.eval_freq:-1] [--aggregate-only]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
PRECISIONS = ("fp32", "bf16")
METRICS = ("score_val_acc", "reward_val_acc", "k", "agreement", "kl", "pearson", "success_rate")


def run_grid(args: argparse.Namespace, precision: str) -> None:
    cmd = [
        sys.executable, str(ROOT / "zoo" / "benchmark.py"), "--envs", *args.envs, "--methods", "cuda",
        "--seeds", *map(str, args.seeds), "--out", str(Path(args.out) / precision), "--n-jobs", str(args.n_jobs),
        "--precision", precision, "--train-args", "-conf", str(ROOT / "zoo" / "hyperparams" / args.conf),
    ]  # fmt: skip
    if args.params:
        cmd += ["-params", *args.params]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def val_preferences(dataset, n_pairs: int = 2000):
    from sb3_pref.data.teacher import ScriptedTeacher

    return ScriptedTeacher(segment_length=25).sample(dataset, n_pairs=n_pairs, segment_length=25, seed=123, split="val")


def measure_run(run: Path, datasets: dict) -> dict:
    from sb3_pref.reward.ensemble import RewardEnsemble
    from sb3_pref.reward.relabel import pearson
    from sb3_pref.zoo.enjoy import run_config, run_dataset, run_dataset_key

    config = run_config(run)
    summary = json.loads((run / "summary.json").read_text())
    diagnostics = json.loads((run / "diagnostics.json").read_text())
    env = summary["env"]
    key = run_dataset_key(config)
    if key not in datasets:
        ds = run_dataset(config)
        datasets[key] = (ds, val_preferences(ds))
    ds, val = datasets[key]
    reward = RewardEnsemble.load(run / "reward_model.pt", device="cpu")
    row = {
        "env": env, "seed": summary["seed"], "success_rate": summary["success_rate"],
        "agreement": diagnostics.get("agreement"), "kl": diagnostics.get("kl"), "k": diagnostics.get("k"),
        "reward_val_acc": reward.score(val), "pearson": pearson(ds, reward),
        "score_val_acc": None, "run": str(run),
    }  # fmt: skip
    score_path = _score_model_path(diagnostics)
    if score_path is not None and score_path.exists():
        row["score_val_acc"] = RewardEnsemble.load(score_path, device="cpu").score(val)
    return row


def _score_model_path(diagnostics: dict) -> Path | None:
    """The cached score ensemble the run used (the pipeline records the cache entry's path)."""
    from sb3_pref import pipeline as pl

    key = (diagnostics.get("cache_keys") or {}).get("score")
    return None if key is None else pl.cache_dir() / "score" / f"{key}.pt"


def collect(args: argparse.Namespace) -> pd.DataFrame:
    datasets: dict = {}
    rows = []
    for precision in PRECISIONS:
        for summary in sorted((Path(args.out) / precision).glob("runs/*/cuda/seed_*/iql/*/summary.json")):
            row = measure_run(summary.parent, datasets)
            if row["env"] in args.envs and row["seed"] in args.seeds:
                rows.append({"precision": precision, **row})
                print(f"{precision} {row['env']} seed {row['seed']}: " + ", ".join(
                    f"{m} {row[m]:.3f}" for m in METRICS if isinstance(row[m], (int, float))), flush=True)  # fmt: skip
    return pd.DataFrame(rows)


def to_markdown(table: pd.DataFrame) -> str:
    lines = ["| task | " + " | ".join(f"{m} fp32 / bf16" for m in METRICS) + " |", "|---" * (len(METRICS) + 1) + "|"]
    for env, part in table.groupby("env", sort=False):
        cells = []
        for m in METRICS:
            means = [part.loc[part.precision == p, m].astype(float).mean() for p in PRECISIONS]
            cells.append(" / ".join("n/a" if np.isnan(v) else f"{v:.3f}" for v in means))
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    paired = table.pivot_table(index=["env", "seed"], columns="precision", values=list(METRICS), aggfunc="first")
    lines += ["", "Paired difference bf16 - fp32 over the same task and seed (mean, std, min, max, n):", "",
              "| metric | mean | std | min | max | n |", "|---|---|---|---|---|---|"]  # fmt: skip
    for m in METRICS:
        if (m, "bf16") not in paired or (m, "fp32") not in paired:
            continue
        d = (paired[(m, "bf16")].astype(float) - paired[(m, "fp32")].astype(float)).dropna()
        if len(d):
            lines.append(f"| {m} | {d.mean():+.3f} | {d.std(ddof=1) if len(d) > 1 else 0:.3f} | {d.min():+.3f} | "
                         f"{d.max():+.3f} | {len(d)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="logs/parity")
    p.add_argument("--envs", nargs="+", default=["box-close", "dial-turn", "button-press-topdown"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--n-jobs", type=int, default=2)
    p.add_argument("--conf", default="iql_cpu_grid.yml", help="reduced-budget yml under zoo/hyperparams")
    p.add_argument("--params", nargs="*", default=["eval.eval_freq:-1"],
                   help="zoo/train.py -params for every run (default: no in-training evaluation, only the final one)")
    p.add_argument("--aggregate-only", action="store_true")
    args = p.parse_args(argv)
    if not args.aggregate_only:
        for precision in PRECISIONS:
            run_grid(args, precision)
    table = collect(args)
    if table.empty:
        print(f"precision_parity.py: error: no finished runs under {args.out}", file=sys.stderr)
        return 2
    out = Path(args.out)
    table.to_csv(out / "parity.csv", index=False)
    (out / "parity.md").write_text(to_markdown(table))
    print((out / "parity.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
