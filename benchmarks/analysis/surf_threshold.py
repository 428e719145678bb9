"""Which SURF confidence threshold makes the confidence baselines what the paper's Tables 8 and 10 describe?

For each task and seed: the grid's dataset and 500 labeled pairs, the 7 x MR-exp score ensemble (200 epochs, from
the stage cache when a run made it before), then on one candidate pool (10,000 windows, as CUDA):

- ``confidence`` (CS, random pairs kept when sigmoid(R_hi - R_lo) > tau) and ``bucket_confidence`` (BS+CS, CUDA's
  buckets and allocation with that test) for every ``--taus``;
- ``cuda`` (BS+UF, z = 3.1) and ``uncertainty`` (UF) once, for reference.

One CSV row per augmenter: pairs, shortfall, GT agreement (Table 10) and KL to random pairs (Table 8), plus the
score model's return range (what the threshold is measured against). Resumable (rows in the CSV are skipped).

    python benchmarks/analysis/surf_threshold.py --envs button-press-topdown box-close --seeds 0 \\
        --out benchmarks/results/surf_threshold.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from scipy.special import logit

from sb3_pref.zoo import paper as _paper

TAUS = [0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999]
# The paper's Table 8 (KL) and Table 10 (agreement) per task: CS, BS+CS, BS+UF (CUDA) (sb3_pref/zoo/paper.py)
PAPER = {
    env: {key: tuple(_paper.paper_value(table, m, env) for m in ("confidence", "bucket_confidence", "cuda"))
          for key, table in (("kl", _paper.TABLE8), ("agreement", _paper.TABLE10))}
    for env in _paper.TASKS
}  # fmt: skip
KEYS = ["env", "seed", "method", "tau"]


def score_model(env: str, seed: int, score_epochs: int):
    from sb3_pref import pipeline as pl
    from sb3_pref.pipeline.config import from_kwargs

    config = from_kwargs(env, augment="cuda", reward=None, seed=seed, score_kwargs={"n_epochs": score_epochs})
    p = pl.Pipeline(config, verbose=1)
    p.score()
    return p.result.dataset, p.result.preferences, p.result.score_model


def rows_for(env: str, seed: int, taus: list[float], done: set, score_epochs: int = 200) -> list[dict]:
    from sb3_pref.augment import AUGMENTERS
    from sb3_pref.augment.diagnostics import diagnose

    todo = [("cuda", None), ("uncertainty", None)] + [(m, t) for t in taus for m in ("confidence", "bucket_confidence")]
    todo = [(m, t) for m, t in todo if (env, str(seed), m, str(t)) not in done]
    if not todo:  # the score ensemble costs ~10 min; skip it when every row is already in the csv
        return []
    ds, prefs, model = score_model(env, seed, score_epochs)
    rows = []
    for method, tau in todo:
        kwargs = {} if tau is None else {"tau": tau}
        aug = AUGMENTERS[method](random_state=seed, **kwargs).fit(prefs, model, dataset=ds)
        d = diagnose(aug, ds)
        R = aug.R_
        rows.append({
            "env": env, "seed": seed, "method": method, "tau": tau, "score_epochs": score_epochs,
            "gap": None if tau is None else float(logit(tau)),
            "n_pairs": d["n_pairs"], "shortfall": d.get("shortfall"), "k": d.get("k"),
            "agreement": d["agreement"], "kl": d["kl"],
            "R_min": float(R.min()), "R_max": float(R.max()), "R_std": float(R.std()),
        })  # fmt: skip
        print(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in rows[-1].items()), flush=True)
    return rows


def write(table: pd.DataFrame, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    table.to_csv(tmp, index=False)
    tmp.replace(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["button-press-topdown", "box-close"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--taus", nargs="+", type=float, default=TAUS)
    parser.add_argument("--score-epochs", type=int, default=200, help="the score ensemble's epochs (paper: 200)")
    parser.add_argument("--out", default="benchmarks/results/surf_threshold.csv")
    args = parser.parse_args(argv)
    bad = [t for t in args.taus if not 0.5 <= t < 1]
    if bad:
        print(f"surf_threshold.py: error: --taus: {bad[0]} is not in [0.5, 1)", file=sys.stderr)
        return 2
    out = Path(args.out)
    table = pd.read_csv(out) if out.exists() else pd.DataFrame(columns=KEYS)
    done = {(e, str(s), m, "None" if pd.isna(t) else str(t)) for e, s, m, t in table[KEYS].itertuples(index=False)}
    for env in args.envs:
        for seed in args.seeds:
            new = rows_for(env, seed, args.taus, done, args.score_epochs)
            if new:
                table = pd.concat([table, pd.DataFrame(new)], ignore_index=True) if len(table) else pd.DataFrame(new)
                write(table, out)
    for env, paper in PAPER.items():
        if env in set(table["env"]):
            print(f"{env}: paper KL CS/BS+CS/CUDA {paper['kl']}, agreement {paper['agreement']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
