"""``sb3-pref augment``: label pairs with the scripted teacher, train the score ensemble, augment, diagnose.

Writes into ``--out`` (default ``./augment/<env>-<method>-s<seed>/``): ``labeled.csv`` (the teacher's pairs),
``pairs.csv`` (F_aug), ``refined.csv`` (F_l U F_aug), ``diagnostics.json``, ``heatmap.png`` and ``score_model.pt``.

The score ensemble and the augmentation are the pipeline's stages (``sb3_pref.pipeline.fit_score_model``,
``augment_preferences``) and share its cache (``$SB3_PREF_DATA/cache``) with ``sb3-pref train``: augmenting the
same labels with ``cuda``, then ``confidence``, trains the ensemble once. ``--no-cache`` neither reads nor writes it.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.precision import PRECISIONS
from sb3_pref.utils import DataError, atomic_path

METHODS = (
    "cuda", "random", "confidence", "uncertainty", "bucket_confidence", "lire", "seqrank", "none", "lire+cuda", "seqrank+cuda",
)
OUTPUTS = ("labeled.csv", "pairs.csv", "refined.csv", "diagnostics.json", "heatmap.png", "score_model.pt")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", required=True, help="task name, e.g. box-close (MetaWorld) or walker-walk")
    parser.add_argument("--method", default="cuda", choices=METHODS, help="augmenter (X+cuda: CUDA on top of X's feedback)")
    parser.add_argument("--dataset", default=None,
                        help="an offline dataset (.npz, LiRE .pkl, D4RL .hdf5, Minari folder; default: the cached "
                             "collect_dataset(env, seed=--data-seed))")
    parser.add_argument("--out", default=None, help="output folder (default ./augment/<env>-<method>-s<seed>)")
    parser.add_argument("--n-feedback", type=int, default=500, help="teacher labels: labeled pairs, or LiRE/SeqRank queries")
    parser.add_argument("--n-pairs", type=int, default=10_000, help="augmented pairs aimed for (n)")
    parser.add_argument("--n-candidates", type=int, default=10_000, help="candidate training windows")
    parser.add_argument("--segment-length", type=int, default=25)
    parser.add_argument("--z", type=float, default=3.1, help="CUDA / uncertainty margin (Eq. 8)")
    parser.add_argument("--tau", type=float, default=0.999, help="confidence threshold")
    parser.add_argument("--k-max", type=int, default=20, help="K: buckets searched in [K/2, K]")
    parser.add_argument("--n-members", type=int, default=7, help="score ensemble size")
    parser.add_argument("--epochs", type=int, default=200, help="score ensemble training epochs")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="score ensemble matmul precision (auto: bf16 where the CPU/GPU has fast bf16; docs/precision.md)")
    parser.add_argument("--score-model", default=None,
                        help="a saved RewardEnsemble to reuse (skips training; it must be trained on the same labels)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the score ensemble and the augmenter; also of the dataset and the labeled pairs "
                             "unless --data-seed / --feedback-seed are given")
    parser.add_argument("--data-seed", type=int, default=None,
                        help="seed of the collected dataset (default: --seed; `sb3-pref train` uses data.seed, 0)")
    parser.add_argument("--feedback-seed", type=int, default=None,
                        help="seed of the teacher's labeled pairs (default: --seed; `sb3-pref train` uses "
                             "feedback.seed, 0)")
    parser.add_argument("--no-cache", action="store_true", default=False,
                        help="recompute the score ensemble and the augmentation (do not read or write the cache)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output folder")


def _augmenter_kwargs(method: str, args: argparse.Namespace) -> dict[str, Any]:
    common = {"random_state": args.seed, "segment_length": args.segment_length}
    if method in ("lire", "seqrank"):
        return {**common, "n_queries": args.n_feedback}
    if method == "none":
        return common
    kw = {**common, "n_pairs": args.n_pairs, "n_candidates": args.n_candidates}
    if method in ("cuda", "uncertainty"):
        kw["z"] = args.z
    if method in ("confidence", "bucket_confidence"):
        kw["tau"] = args.tau
    if method in ("cuda", "bucket_confidence"):
        kw["k_max"] = args.k_max
    return kw


def _seeds(args: argparse.Namespace) -> tuple[int, int]:
    """(dataset seed, labeled-pairs seed): ``--data-seed`` / ``--feedback-seed``, each defaulting to ``--seed``."""
    data_seed = args.seed if args.data_seed is None else args.data_seed
    feedback_seed = args.seed if args.feedback_seed is None else args.feedback_seed
    return int(data_seed), int(feedback_seed)


def _load_dataset(args: argparse.Namespace) -> Any:
    from sb3_pref.pipeline import load_dataset

    if args.dataset is not None and not Path(args.dataset).exists():
        raise DataError("dataset file not found", Path(args.dataset))
    # The same call as `sb3-pref train`'s dataset stage (collect_dataset(env, seed=data.seed) unless a file is given).
    return load_dataset(args.env, args.dataset, seed=_seeds(args)[0])


def _file_sha256(path: str | Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:20]


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def run(args: argparse.Namespace) -> int:
    from sb3_pref import pipeline as pl
    from sb3_pref.augment import make_augmenter
    from sb3_pref.augment.diagnostics import diagnose, reward_correlation
    from sb3_pref.data.teacher import ScriptedTeacher

    default_out = Path("augment") / f"{args.env}-{args.method.replace('+', '-')}-s{args.seed}"
    out = Path(args.out) if args.out is not None else default_out
    existing = [name for name in OUTPUTS if (out / name).exists()]
    if existing and not args.force:
        raise FileExistsError(f"{out} already holds {', '.join(existing)}; pass --force to overwrite")
    if args.n_feedback < 1:
        raise DataError(f"must be positive, got {args.n_feedback}", field="--n-feedback")
    if args.score_model is not None and not Path(args.score_model).exists():
        raise DataError("score model file not found", Path(args.score_model))

    t0 = time.perf_counter()
    dataset = _load_dataset(args)
    _, feedback_seed = _seeds(args)
    # The scripted teacher as `sb3-pref train` builds it (feedback.teacher = {}): deterministic, so its noise seed
    # (random_state) plays no part in the labels.
    teacher_kwargs = {"segment_length": args.segment_length}
    teacher = ScriptedTeacher(**teacher_kwargs)
    cache = not args.no_cache
    common = {"cache": cache, "dataset_fp": pl.fingerprint_dataset(dataset)}
    base, _, on_top = args.method.partition("+")
    timing: dict[str, Any] = {}
    ensemble = None
    augmented = refined = None
    stats: dict[str, Any] = {}
    if base in pl.TEACHER_AUGMENTERS:
        # LiRE / SeqRank spend the label budget on teacher queries: the pipeline's augment stage (cached).
        rank_note: dict[str, Any] = {}
        ts = time.perf_counter()
        _, ranked, labeled, rank_stats = pl.augment_preferences(
            None, base, dataset=dataset, teacher_kwargs=teacher_kwargs, seed=args.seed, _note=rank_note,
            heatmap_path=None if on_top else out / "heatmap.png", **common, **_augmenter_kwargs(base, args),
        )  # fmt: skip
        rank_seconds = time.perf_counter() - ts
        if on_top:
            timing.update(
                ranking_cache_hit=bool(rank_note["hit"]), ranking_seconds=rank_seconds,
                ranking_fit_seconds=rank_stats.get("seconds"),
            )  # fmt: skip
        else:
            augmented, refined, stats = ranked, labeled, dict(rank_stats)
            stats.update(pl.stage_seconds(rank_stats, None, None, rank_note, rank_seconds))
            _copy_heatmap(rank_note, out, stats, cache)
    else:
        labeled = pl.label_preferences(dataset, args.n_feedback, args.segment_length, feedback_seed, teacher_kwargs)
    if base not in pl.TEACHER_AUGMENTERS or on_top:
        method = on_top or base
        augmenter = make_augmenter(method, **_augmenter_kwargs(method, args))
        if not augmenter.uses_score_model:  # "none": the labeled set unchanged
            ta = time.perf_counter()
            augmenter.fit(labeled, None, dataset=dataset)
            augmented, refined = augmenter.pairs_, augmenter.refined_
            stats = diagnose(augmenter, dataset, teacher=teacher, heatmap_path=out / "heatmap.png", force=True)
            stats.update(pl.stage_seconds(stats, None, None, {"hit": False}, time.perf_counter() - ta))
        else:
            score_note: dict[str, Any] = {}
            ts = time.perf_counter()
            if args.score_model is not None:
                from sb3_pref.reward.ensemble import RewardEnsemble

                ensemble = RewardEnsemble.load(args.score_model)
                score_key = "file:" + _file_sha256(args.score_model)  # the augmentation's cache key names the file
                print(f"Loaded score models from {args.score_model}")
            else:
                print(
                    f"Score ensemble: {args.n_members} x MR-exp, {args.epochs} epochs on {len(labeled)} labeled pairs"
                    + (" (from the cache if it holds them) ..." if cache else " ..."), flush=True,
                )  # fmt: skip
                ensemble = pl.fit_score_model(
                    labeled, args.seed, _note=score_note, kind="exp", n_members=args.n_members, n_epochs=args.epochs,
                    precision=args.precision, verbose=1, **common,
                )  # fmt: skip
                score_key = score_note["key"]
                out.mkdir(parents=True, exist_ok=True)
                if cache:
                    shutil.copyfile(score_note["path"], out / "score_model.pt")
                else:
                    ensemble.save(out / "score_model.pt", force=True)
                how = "loaded from the cache" if score_note["hit"] else "trained"
                print(f"Score ensemble {how} in {time.perf_counter() - ts:.1f} s", flush=True)
            score_seconds = time.perf_counter() - ts
            augment_note: dict[str, Any] = {}
            ta = time.perf_counter()
            _, augmented, refined, stats = pl.augment_preferences(
                labeled, method, ensemble, dataset=dataset, teacher_kwargs=teacher_kwargs, seed=args.seed,
                score_key=score_key, _note=augment_note, heatmap_path=out / "heatmap.png", **common,
                **_augmenter_kwargs(method, args),
            )  # fmt: skip
            augment_seconds = time.perf_counter() - ta
            stats = dict(stats)
            stats.update(pl.stage_seconds(stats, score_note or None, score_seconds, augment_note, augment_seconds))
            if args.score_model is not None:
                stats.update(score_cache_hit=None, score_model_file=str(args.score_model))
            _copy_heatmap(augment_note, out, stats, cache)
            # Kept from before the shared cache: this run's wall time getting the score model (as score_seconds).
            stats["score_model_seconds"] = score_seconds
    assert augmented is not None and refined is not None
    stats.update(timing)
    if "ranking_fit_seconds" in timing and stats.get("seconds_from_scratch") is not None:
        stats["seconds_from_scratch"] += timing["ranking_fit_seconds"] or 0.0
    stats.setdefault("score_model_seconds", 0.0)
    stats.update(
        env=args.env, method=args.method, seed=args.seed, data_seed=_seeds(args)[0], feedback_seed=feedback_seed,
        n_labeled=len(labeled), n_refined=len(refined),
    )  # fmt: skip
    if ensemble is not None:
        stats["score_model_train_accuracy"] = float(np.mean(ensemble.train_accuracy_))
        stats["score_model_reward_correlation"] = reward_correlation(
            ensemble, dataset, max_rows=50_000, random_state=args.seed
        )
    labeled.save(out / "labeled.csv", force=True)
    augmented.save(out / "pairs.csv", force=True)
    refined.save(out / "refined.csv", force=True)
    stats["total_seconds"] = time.perf_counter() - t0
    with atomic_path(out / "diagnostics.json", force=True) as tmp:
        tmp.write_text(json.dumps(_json_ready(stats), indent=2) + "\n")
    k = stats.get("k")
    score = ""
    if stats.get("score_cache_hit") is not None:
        fit = stats.get("score_fit_seconds")
        fit_text = "" if fit is None else f", fit {fit:.1f} s"
        score = f", score models {'cache hit' if stats['score_cache_hit'] else 'trained'}{fit_text}"
    print(
        f"{args.env} {args.method}: {stats['n_pairs']} augmented pairs (+{len(labeled)} labeled), "
        f"agreement {stats['agreement']:.3f}, KL to random {stats['kl']:.4f}"
        + (f", k = {k}" if k is not None else "")
        + f", augmentation {stats['seconds']:.2f} s{' (cache hit)' if stats.get('augment_cache_hit') else ''}"
        + score + f"; total {stats['total_seconds']:.1f} s"
    )
    print(f"Wrote {out}/: {', '.join(name for name in OUTPUTS if (out / name).exists())}")
    return 0


def _copy_heatmap(note: dict[str, Any], out: Path, stats: dict[str, Any], cache: bool) -> None:
    """The heatmap into ``out``: copied from the cache entry (with the cache on), else written there directly."""
    path = out / "heatmap.png"
    if cache and note.get("folder") is not None and (Path(note["folder"]) / "heatmap.png").exists():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(note["folder"]) / "heatmap.png", path)
    if stats.get("heatmap") is not None:
        stats["heatmap"] = str(path)
