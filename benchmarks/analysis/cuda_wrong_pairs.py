"""Do CUDA's wrong pairs cost it success? (CUDA lost to MR-linear on sweep, docs/benchmark.md).

A grid CUDA run's folder holds its 500 labeled pairs (``feedback.csv``) and CUDA's augmented pairs
(``augmented_preferences.csv``). This script trains the grid's reward model (3 x MR-linear) and IQL again on the
labeled pairs plus a changed copy of the augmented ones, with everything else the grid's (``-conf iql_grid``, the
same seed; the reward model's 3,200 gradient steps whatever the number of pairs, except in ``uncapped``):

- ``oracle``: the augmented pairs whose label disagrees with the ground-truth segment returns are dropped (a pair
  of exactly equal returns is kept);
- ``random-drop``: as many augmented pairs dropped, chosen at random (the control: fewer pairs alone);
- ``teacher-ties``: the augmented pairs the scripted teacher would call a tie (|dR| below its threshold, 12.5 for
  25 steps) relabeled 0.5, as the 500 labeled pairs are;
- ``unchanged``: the augmented pairs as they are (the control of ``uncapped``: the grid's CUDA run again, its
  pairs read back from the files);
- ``uncapped``: the augmented pairs unchanged, the reward model trained for its 200 epochs without the 3,200-step
  cap (``-params reward.max_steps:null``; the grid's reward-model cap undone: ~20x the gradient steps on ~10k pairs).

Each (task, seed, variant) is one ``zoo/train.py`` run under ``--out``; a finished one is not run again. Rows go to
``--results`` (atomically), beside the grid's CUDA and MR-linear success for the same seed. ``--describe`` trains
nothing and prints, per run, which of the pairs are near-ties (|dR| below the teacher's tie threshold) and which are
wrong by GT. The grid's own run folders are needed (``zoo/benchmark.py --out``; the published ones under
docs/benchmark/ keep no pairs)::

    python benchmarks/analysis/cuda_wrong_pairs.py --grid logs/benchmark/grid --envs sweep --seeds 1 2 \\
        --variants oracle teacher-ties --out logs/benchmark/cuda_wrong_pairs --results benchmarks/results/cuda_oracle.csv
    python benchmarks/analysis/cuda_wrong_pairs.py --grid logs/benchmark/grid --envs box-close dial-turn sweep --seeds 1 2 --describe
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_pref.augment.diagnostics import _pair_returns
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.utils import atomic_path
from sb3_pref.zoo.enjoy import run_config, run_dataset

VARIANTS = ("oracle", "random-drop", "teacher-ties", "unchanged", "uncapped")
TRAIN_PARAMS = {"uncapped": ("reward.max_steps:null",)}  # zoo/train.py -params of a variant (default: none)


class OracleError(ValueError):
    """Bad input: a missing run folder or an unknown variant."""


def check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise OracleError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")


def return_gap(pairs: PreferenceDataset) -> np.ndarray:
    """GT segment return of the second segment minus the first's, per pair (the pairs' bound dataset)."""
    r1, r2, _ = _pair_returns(pairs, None)
    return r2 - r1


def wrong_by_gt(pairs: PreferenceDataset) -> np.ndarray:
    """Hard labels whose preferred segment has the smaller GT segment return (ties and equal returns: False)."""
    d = return_gap(pairs)
    return ((pairs.mu > 0.5) & (d < 0)) | ((pairs.mu < 0.5) & (d > 0))


def changed_pairs(
    augmented: PreferenceDataset, variant: str, seed: int = 0, teacher: ScriptedTeacher | None = None
) -> PreferenceDataset:
    """The augmented pairs as ``variant`` changes them (module docstring)."""
    check_variant(variant)
    wrong = wrong_by_gt(augmented)
    if variant == "oracle":
        return augmented.subset(~wrong)
    if variant in ("unchanged", "uncapped"):
        return augmented
    if variant == "random-drop":
        drop = np.random.default_rng(seed).choice(len(augmented), size=int(wrong.sum()), replace=False)
        return augmented.subset(np.setdiff1d(np.arange(len(augmented)), drop))
    a = augmented
    t_mu = (teacher or ScriptedTeacher()).compare(a.dataset, a.episode_1, a.start_1, a.episode_2, a.start_2, a.segment_length)
    mu = np.where(t_mu == 0.5, 0.5, a.mu).astype(np.float32)
    return PreferenceDataset(
        a.episode_1, a.start_1, a.episode_2, a.start_2, mu, length_1=a.segment_length, source=a.source, dataset=a.dataset
    )


def describe(labeled: PreferenceDataset, augmented: PreferenceDataset, teacher: ScriptedTeacher) -> dict[str, float]:
    """Shares of the labeled pairs that are ties, and of the augmented pairs that are near-ties (|dR| below the
    teacher's tie threshold), wrong by GT, wrong and near-tie, wrong and not; median |dR| of the wrong and of all."""
    a, d = augmented, return_gap(augmented)
    near, wrong = np.abs(d) < teacher.tie_threshold(a.dataset, a.segment_length), wrong_by_gt(a)
    return {"labeled_ties": float(np.mean(labeled.mu == 0.5)), "near_tie": float(near.mean()),
            "wrong": float(wrong.mean()), "wrong_near_tie": float(np.mean(wrong & near)),
            "wrong_far": float(np.mean(wrong & ~near)),
            "median_dr_wrong": float(np.median(np.abs(d[wrong]))) if wrong.any() else float("nan"),
            "median_dr": float(np.median(np.abs(d)))}  # fmt: skip


def grid_run(grid: Path, env: str, seed: int, method: str = "cuda") -> Path:
    """The finished grid run of ``method`` on ``env`` at ``seed`` (its folder with summary.json)."""
    found = sorted((grid / "runs" / env / method / f"seed_{seed}").glob("*/*/summary.json"))
    if not found:
        raise OracleError(f"no finished {method} run of {env} seed {seed} under {grid / 'runs'}")
    return found[-1].parent


def load_run_pairs(run: Path) -> tuple[PreferenceDataset, PreferenceDataset, dict]:
    """(labeled pairs, augmented pairs, config) of a grid CUDA run, bound to its dataset."""
    for name in ("feedback.csv", "augmented_preferences.csv", "config.yml"):
        if not (run / name).exists():
            raise OracleError(f"{run / name}: no such file (a CUDA run of zoo/train.py writes it)")
    config = run_config(run)
    dataset = run_dataset(config)
    labeled = PreferenceDataset.load(run / "feedback.csv", dataset)
    return labeled, PreferenceDataset.load(run / "augmented_preferences.csv", dataset), config


def run_teacher(config: dict, pairs: PreferenceDataset) -> ScriptedTeacher:
    """The scripted teacher of a run's config (``feedback.teacher``)."""
    return ScriptedTeacher(segment_length=pairs.segment_length, **((config.get("feedback") or {}).get("teacher") or {}))


def train(env: str, seed: int, pairs_file: Path, folder: Path, params: tuple[str, ...] = ()) -> Path:
    """One zoo/train.py run on ``pairs_file`` (no augmentation; ``params``: its ``-params``), or the one already
    finished in ``folder``."""
    done = sorted(folder.glob("iql/*/summary.json"))
    if not done:
        argv = [sys.executable, "-m", "sb3_pref.commands.train", "--algo", "iql", "--env", env, "--seed", str(seed),
                "-f", str(folder), "--augment", "none", "--reward", "mr-linear", "-conf", "iql_grid",
                "--feedback-file", str(pairs_file), *(("-params", *params) if params else ())]  # fmt: skip
        with open(folder / "train.log", "a") as log:
            rc = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise OracleError(f"zoo/train.py failed (rc {rc}): {folder / 'train.log'}")
        done = sorted(folder.glob("iql/*/summary.json"))
    return done[-1].parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", required=True, help="a zoo/benchmark.py output folder holding the CUDA runs")
    p.add_argument("--envs", nargs="+", required=True)
    p.add_argument("--seeds", nargs="+", type=int, required=True)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--out", help="where the runs go")
    p.add_argument("--results", help="the CSV of rows (rewritten with every finished run)")
    p.add_argument("--describe", action="store_true", help="print the pairs' near-ties and GT errors; train nothing")
    args = p.parse_args(argv)
    if not args.describe and (args.out is None or args.results is None):
        p.error("--out and --results are required (unless --describe)")
    grid = Path(args.grid)
    try:
        for v in args.variants:
            check_variant(v)
        runs = {(env, seed): grid_run(grid, env, seed) for env in args.envs for seed in args.seeds}
        for env, seed in runs:
            grid_run(grid, env, seed, "mr-linear")
    except OracleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results = None if args.describe else Path(args.results)
    rows = pd.read_csv(results).to_dict("records") if results is not None and results.exists() else []
    try:
        if args.describe:
            _describe_all(runs)
            return 0
        _run_all(runs, args.variants, grid, Path(args.out), results, rows)
    except (ValueError, FileNotFoundError) as exc:  # OracleError, or a config.yml that is not a run's (run_config)
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(pd.DataFrame(rows).to_string(index=False) if rows else "no rows")
    return 0


def _describe_all(runs: dict) -> None:
    # every run's pairs are read before the table's first line, so a bad config.yml prints no half table
    described = {}
    for key, run in runs.items():
        labeled, augmented, config = load_run_pairs(run)
        described[key] = describe(labeled, augmented, run_teacher(config, augmented))
    print("| task | seed | labeled ties | augmented near-ties | wrong by GT | wrong, near-tie | wrong, not | "
          "median dR wrong / all |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    for (env, seed), f in described.items():
        cells = [f"{f['labeled_ties']:.2f}", f"{f['near_tie']:.2f}", f"{f['wrong']:.3f}", f"{f['wrong_near_tie']:.3f}",
                 f"{f['wrong_far']:.3f}", f"{f['median_dr_wrong']:.1f} / {f['median_dr']:.1f}"]  # fmt: skip
        print(f"| {env} | {seed} | {' | '.join(cells)} |")


def _run_all(runs: dict, variants: list[str], grid: Path, out: Path, results: Path, rows: list[dict]) -> None:
    for (env, seed), run in runs.items():
        labeled, augmented, config = load_run_pairs(run)
        teacher = run_teacher(config, augmented)
        wrong = wrong_by_gt(augmented)
        grid_summary = {
            m: json.loads((grid_run(grid, env, seed, m) / "summary.json").read_text()) for m in ("cuda", "mr-linear")
        }
        for variant in variants:
            if any(r["env"] == env and r["seed"] == seed and r["variant"] == variant for r in rows):
                continue
            folder = out / env / variant / f"seed_{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            changed = changed_pairs(augmented, variant, seed, teacher)
            pairs_file = labeled.concat(changed).save(folder / "pairs.csv")
            print(f"[oracle] {env} seed {seed} {variant}: {len(changed)} of {len(augmented)} augmented pairs "
                  f"({int(wrong.sum())} wrong by GT); training (unless finished before)", flush=True)  # fmt: skip
            done = train(env, seed, pairs_file, folder, TRAIN_PARAMS.get(variant, ()))
            summary = json.loads((done / "summary.json").read_text())
            rows.append({"env": env, "seed": seed, "variant": variant, "augmented": len(changed),
                         "ties": int((changed.mu == 0.5).sum()), "wrong_in_cuda": int(wrong.sum()),
                         "success_rate": summary["success_rate"], "reward_pearson": summary.get("reward_pearson"),
                         "cuda_success": grid_summary["cuda"]["success_rate"],
                         "mr_linear_success": grid_summary["mr-linear"]["success_rate"]})  # fmt: skip
            print(f"[oracle] {env} seed {seed} {variant}: success {summary['success_rate']:.2f} (grid: CUDA "
                  f"{rows[-1]['cuda_success']:.2f}, MR-linear {rows[-1]['mr_linear_success']:.2f})", flush=True)  # fmt: skip
            results.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(results) as tmp:
                pd.DataFrame(rows).to_csv(tmp, index=False)


if __name__ == "__main__":
    sys.exit(main())
