"""``sb3-pref augment``: label pairs with the scripted teacher, train the score ensemble, augment, diagnose.

Writes into ``--out`` (default ``./augment/<env>-<method>-s<seed>/``): ``labeled.csv`` (the teacher's pairs),
``pairs.csv`` (F_aug), ``refined.csv`` (F_l U F_aug), ``diagnostics.json``, ``heatmap.png`` and ``score_model.pt``.

The flags build a ``PipelineConfig`` and the pipeline's stages run up to the augmentation (``Pipeline.run(
until="augment")``), sharing the stage cache (``$SB3_PREF_DATA/cache``) with ``sb3-pref train``: augmenting the same
labels with ``cuda``, then ``confidence``, trains the ensemble once. ``--no-cache`` neither reads nor writes it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.augment import NoAugmenter
from sb3_pref.augment.diagnostics import diagnose, reward_correlation
from sb3_pref.commands.common import add_import_argument, add_trust_arguments
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.pipeline import AugmentConfig, DataConfig, FeedbackConfig, Pipeline, PipelineConfig, ScoreConfig
from sb3_pref.precision import PRECISIONS
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import DataError, atomic_path, check_folder_target, data_root, file_sha256, to_json
from sb3_pref.zoo.hyperparams import load_parts

OUTPUTS = ("labeled.csv", "pairs.csv", "refined.csv", "diagnostics.json", "heatmap.png", "score_model.pt")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", required=True, help="task name, e.g. box-close (MetaWorld) or walker-walk")
    parser.add_argument(
        "--method", default="cuda",
        help="augmenter (sb3_pref.augment.augment_methods(): cuda, random, confidence, uncertainty, bucket_confidence, "
        "lire, seqrank, none, or X+Y such as lire+cuda: CUDA on LiRE's feedback; or one you registered)",
    )  # fmt: skip
    parser.add_argument(
        "--dataset",
        default=None,
        help="an offline dataset (.npz, LiRE .pkl, D4RL .hdf5, Minari folder; default: the cached "
        "collect_dataset(env, seed=--data-seed))",
    )
    parser.add_argument("--out", default=None, help="output folder (default ./augment/<env>-<method>-s<seed>)")
    parser.add_argument("--n-feedback", type=int, default=500, help="teacher labels: labeled pairs, or LiRE/SeqRank queries")
    parser.add_argument(
        "--n-pairs", type=int, default=None, help="augmented pairs aimed for (n) (default: the augmenter's, 10000)"
    )
    parser.add_argument(
        "--n-candidates", type=int, default=None, help="candidate training windows (default: the augmenter's, 10000)"
    )
    parser.add_argument("--segment-length", type=int, default=25)
    parser.add_argument("--z", type=float, default=None, help="CUDA / uncertainty margin (Eq. 8; default 3.1)")
    parser.add_argument("--tau", type=float, default=None, help="confidence threshold (default 0.999)")
    parser.add_argument("--k-max", type=int, default=None, help="K: buckets searched in [K/2, K] (default 20)")
    parser.add_argument("--n-members", type=int, default=7, help="score ensemble size")
    parser.add_argument("--epochs", type=int, default=200, help="score ensemble training epochs")
    parser.add_argument(
        "--precision",
        default="auto",
        choices=PRECISIONS,
        help="score ensemble matmul precision (auto: bf16 where the CPU/GPU has fast bf16; docs/precision.md)",
    )
    parser.add_argument(
        "--score-model",
        default=None,
        help="a saved RewardEnsemble to reuse (skips training; it must be trained on the same labels)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the score ensemble and the augmenter; also of the dataset and the labeled pairs "
        "unless --data-seed / --feedback-seed are given",
    )
    parser.add_argument(
        "--data-seed",
        type=int,
        default=None,
        help="seed of the collected dataset (default: --seed; `sb3-pref train` uses data.seed, 0)",
    )
    parser.add_argument(
        "--feedback-seed",
        type=int,
        default=None,
        help="seed of the teacher's labeled pairs (default: --seed; `sb3-pref train` uses feedback.seed, 0)",
    )
    parser.add_argument(
        "--no-cache",
        action="store_true",
        default=False,
        help="recompute the score ensemble and the augmentation (do not read or write the cache)",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    add_import_argument(parser)
    add_trust_arguments(parser, mismatch=False)


def _augment_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The augmenter flags given on the command line (the rest keep the augmenter's defaults)."""
    flags = {"n_pairs": args.n_pairs, "n_candidates": args.n_candidates, "z": args.z, "tau": args.tau, "k_max": args.k_max}
    return {k: v for k, v in flags.items() if v is not None}


def build_config(args: argparse.Namespace) -> Any:
    """The ``PipelineConfig`` these flags describe (stopping after the augmentation), validated."""
    data_seed, feedback_seed = _seeds(args)
    config = PipelineConfig(
        env=args.env, seed=args.seed, data=DataConfig(seed=data_seed),
        feedback=FeedbackConfig(n_feedback=args.n_feedback, segment_length=args.segment_length, seed=feedback_seed),
        score=ScoreConfig({"n_members": args.n_members, "n_epochs": args.epochs, "precision": args.precision}),
        augmentation=AugmentConfig(args.method, _augment_flags(args)), reward=None, cache=not args.no_cache,
    )  # fmt: skip
    return config.validate()


def _seeds(args: argparse.Namespace) -> tuple[int, int]:
    """(dataset seed, labeled-pairs seed): ``--data-seed`` / ``--feedback-seed``, each defaulting to ``--seed``."""
    data_seed = args.seed if args.data_seed is None else args.data_seed
    feedback_seed = args.seed if args.feedback_seed is None else args.feedback_seed
    return int(data_seed), int(feedback_seed)


def run(args: argparse.Namespace) -> int:
    load_parts(args.imports)
    default_out = Path("augment") / f"{args.env}-{args.method.replace('+', '-')}-s{args.seed}"
    out = check_folder_target(Path(args.out) if args.out is not None else default_out, "--out")
    existing = [name for name in OUTPUTS if (out / name).exists()]
    if existing and not args.force:
        raise FileExistsError(f"{out} already holds {', '.join(existing)}; pass --force to overwrite")
    if args.score_model is not None and not Path(args.score_model).exists():
        raise DataError("score model file not found", Path(args.score_model))
    if args.dataset is not None and not args.dataset.startswith("minari:") and not Path(args.dataset).exists():
        raise DataError("dataset file not found", Path(args.dataset))
    config = build_config(args)
    data_root()  # $SB3_PREF_DATA must be a folder (the dataset and stage cache)
    for key, why in config.ignored.items():
        print(f"note: {key} ignored ({why})")

    t0 = time.perf_counter()
    score_model = score_key = None
    if args.score_model is not None and config.uses_score_model:
        score_model = RewardEnsemble.load(args.score_model)
        score_key = "file:" + file_sha256(args.score_model)[:20]  # the augmentation's cache key names the file
        print(f"Loaded score models from {args.score_model}")
    heatmap = None if config.cache else out / "heatmap.png"
    pipeline = Pipeline(
        config, args.dataset, score_model=score_model, score_key=score_key, heatmap_path=heatmap,
        trust_pickle=args.trust_pickle,
    )  # fmt: skip
    result = pipeline.run(until="augment")
    dataset, labeled, augmented, refined = result.dataset, result.preferences, result.augmented, result.refined
    assert labeled is not None and augmented is not None and refined is not None
    stats = dict(result.diagnostics)
    if not stats:  # "none": the labeled set unchanged; its diagnostics say so
        teacher = ScriptedTeacher(**config.feedback.teacher_kwargs())
        stats = diagnose(result.stages["augment"].output.augmenter or _none_augmenter(labeled), dataset, teacher=teacher)
        stats.update(pipeline._timing_keys())
    score = result.stages.get("score")
    if score is not None:
        out.mkdir(parents=True, exist_ok=True)
        if score.path is not None and score.path.exists():
            shutil.copyfile(score.path, out / "score_model.pt")
        elif args.score_model is None:
            score.output.save(out / "score_model.pt", force=True)
        if score.hit is None:
            stats.update(score_cache_hit=None, score_model_file=str(args.score_model))
        stats["score_model_seconds"] = score.seconds
    _copy_heatmap(result.stages["augment"].path, out, stats, config.cache)
    stats.setdefault("score_model_seconds", 0.0)
    data_seed, feedback_seed = _seeds(args)
    stats.update(
        env=args.env, method=args.method, seed=args.seed, data_seed=data_seed, feedback_seed=feedback_seed,
        n_labeled=len(labeled), n_refined=len(refined),
    )  # fmt: skip
    if result.score_model is not None:
        stats["score_model_train_accuracy"] = float(np.mean(result.score_model.train_accuracy_))
        stats["score_model_reward_correlation"] = reward_correlation(
            result.score_model, dataset, max_rows=50_000, random_state=args.seed
        )
    labeled.save(out / "labeled.csv", force=True)
    augmented.save(out / "pairs.csv", force=True)
    refined.save(out / "refined.csv", force=True)
    stats["total_seconds"] = time.perf_counter() - t0
    with atomic_path(out / "diagnostics.json", force=True) as tmp:
        tmp.write_text(json.dumps(to_json(stats), indent=2) + "\n")
    k = stats.get("k")
    score_text = ""
    if stats.get("score_cache_hit") is not None:
        fit = stats.get("score_fit_seconds")
        fit_text = "" if fit is None else f", fit {fit:.1f} s"
        score_text = f", score models {'cache hit' if stats['score_cache_hit'] else 'trained'}{fit_text}"
    print(
        f"{args.env} {args.method}: {stats['n_pairs']} augmented pairs (+{len(labeled)} labeled), "
        f"agreement {stats['agreement']:.3f}, KL to random {stats['kl']:.4f}"
        + (f", k = {k}" if k is not None else "")
        + f", augmentation {stats['seconds']:.2f} s{' (cache hit)' if stats.get('augment_cache_hit') else ''}"
        + score_text
        + f"; total {stats['total_seconds']:.1f} s"
    )
    print(f"Wrote {out}/: {', '.join(name for name in OUTPUTS if (out / name).exists())}")
    return 0


def _none_augmenter(labeled: Any) -> Any:
    return NoAugmenter(segment_length=labeled.segment_length).fit(labeled, None, dataset=labeled.dataset)


def _copy_heatmap(folder: Path | None, out: Path, stats: dict[str, Any], cache: bool) -> None:
    """The heatmap into ``out``: copied from the cache entry (with the cache on), else written there directly."""
    path = out / "heatmap.png"
    if cache and folder is not None and (Path(folder) / "heatmap.png").exists():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(folder) / "heatmap.png", path)
    if stats.get("heatmap") is not None:
        stats["heatmap"] = str(path)
