"""Where CUDA's KL to random pairs comes from, task by task (e.g. button-press-topdown-wall's 0.21 in the grid).

For each task and seed: the grid's dataset, 500 labeled pairs and 7 x MR-exp score ensemble (from the stage cache
when a grid run made it), then on CUDA's candidate pool (10,000 windows):

- ``random``: uniformly random pairs, as many as CUDA's; the KL a finite sample has by chance alone;
- ``buckets``: CUDA's buckets and allocation without the filter (z = 0: every cross-bucket pair passes);
- ``cuda``: the grid's CUDA (z = 3.1);
- ``cuda-centred``: the same with each member's mean per-step reward over the dataset removed before Eq. 5. A
  constant added to a member's per-step reward changes none of its preference probabilities between segments of
  equal length (the Bradley-Terry loss cannot see it), yet it enters u as sqrt(T) times the spread of the offsets.

Each row also holds what the filter does: the pairs it could not find (shortfall, by bucket distance 1 / 2 / 3+),
the score ensemble's margin z * (u_a + u_b) against the gap between neighbouring buckets' mean R, and the share of
u^2 that is the members' offsets (``offset_share``: T * var(offsets) / median u^2); ``r_gt`` is the Pearson
correlation of CUDA's R-hat with the candidates' GT segment returns.

    python benchmarks/analysis/cuda_kl_sources.py --envs box-close button-press-topdown button-press-topdown-wall dial-turn \\
        --seeds 0 --out benchmarks/results/cuda_kl_parts.csv
    python benchmarks/analysis/cuda_kl_sources.py --envs ... --markdown     # the table of docs/benchmark.md from the CSV
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).parent))
from surf_threshold import score_model, write  # the grid's score ensemble; the CSV's atomic write

KEYS = ["env", "seed", "variant"]
VARIANTS = ("cuda", "buckets", "random", "cuda-centred")


def shortfall_by_distance(aug) -> dict[str, float]:
    """Share of the allocated pairs the filter left unfound, for buckets 1, 2 and 3+ apart."""
    k = aug.k_
    i, j = np.triu_indices(k, 1)
    dist = j - i
    out = {}
    for name, sel in (("1", dist == 1), ("2", dist == 2), ("3+", dist >= 3)):
        alloc = aug.allocation_[i[sel], j[sel]].sum()
        out[f"short_d{name}"] = float(aug.shortfall_[i[sel], j[sel]].sum() / alloc) if alloc else 0.0
    return out


def margin_vs_gap(aug) -> dict[str, float]:
    """Median filter margin z (u_a + u_b) of a candidate pair against the median gap of neighbouring bucket means."""
    means = np.array([aug.R_[aug.buckets_ == b].mean() for b in range(aug.k_)])
    gap = float(np.median(np.diff(means)))
    median_u = float(np.median(aug.u_))
    margin = 2 * aug.z * median_u
    return {"median_u": median_u, "bucket_gap": gap, "margin": margin,
            "margin_over_gap": margin / gap if gap else float("nan")}  # fmt: skip


class CentredMembers:
    """A score ensemble whose members' per-step rewards have their mean over ``dataset`` removed."""

    def __init__(self, model, dataset, batch: int = 65_536):
        self.model = model
        sums = 0.0
        for lo in range(0, len(dataset.observations), batch):
            r = model.predict_members(dataset.observations[lo : lo + batch], dataset.actions[lo : lo + batch])
            sums = sums + np.asarray(r, np.float64).sum(axis=1)
        self.offsets_ = sums / len(dataset.observations)

    def predict_members(self, observations, actions):
        return np.asarray(self.model.predict_members(observations, actions), np.float64) - self.offsets_[:, None]


def rows_for(env: str, seed: int, done: set) -> list[dict]:
    from sb3_pref.augment import AUGMENTERS
    from sb3_pref.augment.diagnostics import diagnose

    if all((env, str(seed), name) in done for name in VARIANTS):
        return []
    ds, prefs, model = score_model(env, seed, 200)
    cuda = AUGMENTERS["cuda"](random_state=seed).fit(prefs, model, dataset=ds)
    variants = {
        "cuda": cuda,
        "buckets": AUGMENTERS["cuda"](random_state=seed, z=0.0).fit(prefs, model, dataset=ds),
        "random": AUGMENTERS["random"](random_state=seed, n_pairs=len(cuda.pairs_)).fit(prefs, model, dataset=ds),
    }
    centred = CentredMembers(model, ds)
    variants["cuda-centred"] = AUGMENTERS["cuda"](random_state=seed).fit(prefs, centred, dataset=ds)
    offset_share = float(cuda.segment_length * centred.offsets_.var() / np.median(cuda.u_) ** 2)
    r_gt = float(np.corrcoef(cuda.R_, ds.segment_returns(*cuda.candidates_, cuda.segment_length))[0, 1])
    rows = []
    for name, aug in variants.items():
        if (env, str(seed), name) in done:
            continue
        d = diagnose(aug, ds)
        row = {"env": env, "seed": seed, "variant": name, "n_pairs": d["n_pairs"], "agreement": d["agreement"],
               "kl": d["kl"], "k": d.get("k"), "shortfall": d.get("shortfall"), "offset_share": offset_share,
               "r_gt": r_gt}  # fmt: skip
        if name != "random":
            row.update(shortfall_by_distance(aug))
            row.update(margin_vs_gap(aug))
        rows.append(row)
        print(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    return rows


ROWS = [
    ("random pairs", "random"),
    ("buckets, no filter", "buckets"),
    ("CUDA (the grid's)", "cuda"),
    ("CUDA, member offsets removed", "cuda-centred"),
]


def markdown(table: pd.DataFrame, seed: int = 0) -> str:
    """The table of docs/benchmark.md: KL / agreement per variant (pairs where short of 9,900), then the filter's
    margin over the bucket gap and the offsets' share of u^2."""
    t = table[table["seed"].astype(int) == seed]
    envs = list(dict.fromkeys(t["env"]))
    cell = {(r.env, r.variant): r for r in t.itertuples(index=False)}
    lines = [f"| seed {seed} | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    for label, variant in ROWS:
        cells = []
        for env in envs:
            r = cell.get((env, variant))
            text = "-" if r is None else f"{r.kl:.3f} / {r.agreement:.3f}"
            if r is not None and r.n_pairs < 9_900:
                text += f" ({int(r.n_pairs):,})"
            cells.append(text)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, key in (("CUDA's filter margin 2 z median(u) / gap of neighbouring buckets", "margin_over_gap"),
                       ("share of median u² that is the members' offsets", "offset_share")):  # fmt: skip
        cells = [f"{getattr(cell[(e, 'cuda')], key):.2f}" if (e, "cuda") in cell else "-" for e in envs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/cuda_kl_parts.csv"))
    parser.add_argument("--markdown", action="store_true", help="print the docs table of the rows in --out and exit")
    args = parser.parse_args(argv)
    table = pd.read_csv(args.out) if args.out.exists() else pd.DataFrame(columns=KEYS)
    if args.markdown:
        print(markdown(table[table["env"].isin(args.envs)], args.seeds[0]))
        return 0
    done = {tuple(str(v) for v in r) for r in table[KEYS].itertuples(index=False)}
    for env in args.envs:
        for seed in args.seeds:
            rows = rows_for(env, seed, done)
            if rows:
                table = pd.concat([table, pd.DataFrame(rows)], ignore_index=True) if len(table) else pd.DataFrame(rows)
                write(table, args.out)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
