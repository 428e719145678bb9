"""The pipeline's stages, one function each, in order:

    dataset_stage -> labels_stage -> score_stage -> augment_stage -> reward_stage -> relabel_stage

Each takes the ``PipelineConfig`` and the outputs it needs, and returns a ``StageResult``: the output, the cache key,
whether the cache held it, and the time. ``Pipeline`` (``sb3_pref.pipeline.run``) calls them in this order; every CLI
goes through it. The readers below (``load_dataset``, ``load_feedback``) and the cached fits (``fit_score_model``,
``fit_reward_model``, ``augment_preferences``) are the stages' building blocks, public for scripts.
"""

from __future__ import annotations

import codecs
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np

from sb3_pref.augment import AUGMENTERS
from sb3_pref.augment.diagnostics import diagnose
from sb3_pref.data.collect import collect_dataset
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.make import make_env
from sb3_pref.pipeline.cache import (
    CacheInfo,
    cache_dir,
    cache_key,
    canonical_kwargs,
    class_fingerprint,
    code_fingerprint,
    fingerprint_dataset,
    fingerprint_preferences,
    fit_cached,
    read_card,
    write_card,
)
from sb3_pref.pipeline.config import SCORE_DEFAULTS, PipelineConfig
from sb3_pref.reward import REWARD_MODELS, reward_defaults
from sb3_pref.reward.active import OPRLQuerySelector
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.relabel import relabel
from sb3_pref.utils import DataError, atomic_path, read_pickle, to_json

if TYPE_CHECKING:
    from sb3_pref.augment.base import BaseAugmenter

T = TypeVar("T")


@dataclass
class StageResult(Generic[T]):
    """One stage's output, where it came from and how long it took."""

    name: str
    output: T
    seconds: float = 0.0
    key: str | None = None
    hit: bool | None = None  # None: the stage has no cache entry (computed, given, or read from a file)
    info: str = ""
    fit_seconds: float | None = None  # score / reward: the fit's own time (on a hit, the fit that wrote the entry)
    path: Path | None = None  # the cache entry
    details: dict[str, Any] = field(default_factory=dict)  # labels with OPRL: the rounds' summary


@dataclass
class Augmentation:
    """The augment stage's output: the fitted augmenter (None on a cache hit), F_aug, F_refined, diagnostics."""

    augmenter: BaseAugmenter | None
    augmented: PreferenceDataset
    refined: PreferenceDataset
    diagnostics: dict[str, Any] = field(default_factory=dict)


def _timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------- readers
def load_dataset(
    env_name: str, dataset: OfflineDataset | str | os.PathLike | None = None, trust_pickle: bool = False, **data_kwargs: Any
) -> OfflineDataset:
    """The offline dataset: given, read from a file (.npz native, .pkl LiRE, .hdf5/.h5 D4RL, a Minari folder or
    ``minari:<dataset id>``),
    or collected (and cached) by ``collect_dataset(env_name, **data_kwargs)``."""
    if isinstance(dataset, OfflineDataset):
        return dataset
    if dataset is None:
        kwargs = {k: v for k, v in data_kwargs.items() if v is not None}
        return collect_dataset(env_name, **kwargs)
    if isinstance(dataset, str) and dataset.startswith("minari:"):  # a Minari dataset by id, from the local root
        return OfflineDataset.from_minari(dataset)
    path = Path(dataset)
    if not path.exists():
        raise DataError("dataset file not found", path)
    if path.is_dir():
        return OfflineDataset.from_minari(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return OfflineDataset.load(path)
    if suffix in (".pkl", ".pickle"):
        return OfflineDataset.from_lire(path, trust_pickle=trust_pickle)
    if suffix in (".hdf5", ".h5"):
        return OfflineDataset.from_d4rl(path)
    raise DataError(
        f"unknown dataset file type {suffix!r}; expected .npz, .pkl (LiRE), .hdf5/.h5 (D4RL) or a Minari folder", path
    )


# ---------------------------------------------------------------------------------------------- stage 2: labels
def detect_feedback_format(path: str | os.PathLike, trust_pickle: bool = False) -> str:
    """The label format of a feedback file: ``native`` (.csv/.parquet), ``lire_txt``, ``lire_rlt``, ``uni_rlhf`` or ``pt``.

    Decided by extension, then by content (a CSV header, ``idx idx label`` lines, ``g [..]`` lines, pickle keys).
    A pickle is read with the restricted unpickler (``sb3_pref.utils.read_pickle``) unless ``trust_pickle``; a
    file named ``.csv`` / ``.txt`` / ``.parquet`` is never unpickled.
    """
    path = Path(path)
    if not path.exists():
        raise DataError("feedback file not found", path)
    if path.is_dir():
        raise DataError("is a folder, not a feedback file", path)
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        return "native"
    if suffix in (".pkl", ".pickle"):
        return _pickle_label_format(path, trust_pickle)
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if head.startswith(b"\x80"):
        if suffix in (".csv", ".txt", ".tsv"):
            raise DataError(f"is named {suffix} but holds a pickle; rename it to .pkl if it is a label pickle", path)
        return _pickle_label_format(path, trust_pickle)
    try:  # a character cut by the 4096-byte window is not an error: the rest of it is past the window
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=len(head) < 4096)
    except UnicodeDecodeError as exc:
        raise DataError("cannot tell the label format: not text and not a pickle", path) from exc
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError("feedback file is empty", path)
    first = lines[0]
    if "episode_1" in first and "," in first:
        return "native"
    if "[" in first:
        return "lire_rlt"
    fields = first.replace(",", " ").split()
    if len(fields) == 3 and all(f.lstrip("-").isdigit() for f in fields):
        return "lire_txt"
    raise DataError(
        f"cannot tell the label format from the first line {first[:60]!r}; expected a CSV with a header "
        "(episode_1,start_1,...), LiRE 'idx1 idx2 label' lines, LiRE ranked lists 'g [start, ...]' or a pickle",
        path,
    )


def _pickle_label_format(path: Path, trust_pickle: bool = False) -> str:
    obj = read_pickle(path, trust=trust_pickle)
    keys = set(obj) if isinstance(obj, dict) else set()
    if {"indices_1", "indices_2", "human_label"} <= keys:
        return "uni_rlhf"
    if {"indices", "indices_2", "label_human"} <= keys:
        return "pt"
    raise DataError(
        f"unknown label pickle: keys {sorted(map(str, keys))}; expected Uni-RLHF (indices_1, indices_2, human_label) "
        "or Preference Transformer (indices, indices_2, label_human)",
        path,
    )


def load_feedback(
    path: str | os.PathLike,
    dataset: OfflineDataset,
    segment_length: int = 25,
    trust_pickle: bool = False,
    allow_mismatch: bool = False,
) -> PreferenceDataset:
    """Read human (or any) labels in an importable format, checked against ``dataset`` and bound to it.

    Pickles (Uni-RLHF, PT) load through the restricted unpickler unless ``trust_pickle``. Our own CSV/Parquet files
    record the dataset they were made on; another dataset is refused unless ``allow_mismatch``.
    """
    fmt = detect_feedback_format(path, trust_pickle)
    if fmt == "native":
        prefs = PreferenceDataset.load(path, dataset, allow_mismatch=allow_mismatch)
    elif fmt == "lire_txt":
        prefs = PreferenceDataset.from_lire_txt(path, dataset, segment_length=segment_length)
    elif fmt == "lire_rlt":
        prefs = PreferenceDataset.from_lire_rlt(path, dataset, segment_length=segment_length)
    elif fmt == "uni_rlhf":
        prefs = PreferenceDataset.from_uni_rlhf(path, dataset, segment_length=segment_length, trust_pickle=trust_pickle)
    else:
        prefs = PreferenceDataset.from_pt(path, dataset, segment_length=segment_length, trust_pickle=trust_pickle)
    if len(prefs) == 0:
        raise DataError("feedback file holds no pairs", path)
    prefs.validate(dataset, path)
    if prefs.segment_length != segment_length:
        raise DataError(
            f"labels hold {prefs.segment_length}-step segments but the segment length is {segment_length} "
            "(set feedback.segment_length to match)",
            path,
            "length_1",
        )
    prefs.metadata.setdefault("format", fmt)
    return prefs.bind(dataset)


def label_preferences(
    dataset: OfflineDataset,
    n_feedback: int = 500,
    segment_length: int = 25,
    seed: int = 0,
    teacher_kwargs: dict[str, Any] | None = None,
) -> PreferenceDataset:
    """``n_feedback`` random segment pairs of the training split, labeled by the scripted teacher."""
    teacher = ScriptedTeacher(**(teacher_kwargs or {}))
    return teacher.sample(dataset, n_pairs=n_feedback, segment_length=segment_length, seed=seed)


def select_oprl_preferences(
    config: PipelineConfig, dataset: OfflineDataset, dataset_fp: str | None = None
) -> tuple[PreferenceDataset, dict[str, Any], CacheInfo]:
    """``n_feedback`` pairs chosen by OPRL's disagreement rounds and labeled by the scripted teacher (source
    ``"oprl"``), a summary of the rounds, and the cache entry; cached by the dataset, budget, seed, teacher and
    OPRL settings (``feedback.oprl``: ``OPRLQuerySelector`` arguments)."""
    fb = config.feedback
    params = OPRLQuerySelector(
        n_feedback=fb.n_feedback, segment_length=fb.segment_length, random_state=fb.seed, **config.oprl_kwargs()
    )
    teacher_kwargs = fb.teacher_kwargs()
    fp = dataset_fp or fingerprint_dataset(dataset)
    code = [code_fingerprint("sb3_pref.reward"), code_fingerprint("sb3_pref.data")]
    key = cache_key("labels", "oprl", fp, params.get_params(), teacher_kwargs, code)
    folder = cache_dir(config.cache_root) / "labels" / key
    entry = [folder / "feedback.csv", folder / "summary.json"]
    if config.cache and read_card(folder / "card.json", entry) is not None:
        prefs = PreferenceDataset.load(folder / "feedback.csv", dataset)
        return prefs, json.loads((folder / "summary.json").read_text()), CacheInfo(key, True, folder)
    selector = params.fit(dataset, ScriptedTeacher(**teacher_kwargs))
    prefs = selector.preferences_.bind(dataset)
    rounds = selector.round_
    summary = to_json(
        {
            "query": "oprl",
            "n_rounds": int(selector.n_rounds),
            "pairs_per_round": np.bincount(rounds, minlength=int(selector.n_rounds)),
            "pool_sizes": selector.pool_sizes_,
            "ensemble_accuracy": selector.ensemble_accuracy_,
            "mean_disagreement_per_round": [
                float(np.nanmean(selector.disagreement_[rounds == r])) if r > 0 and np.any(rounds == r) else None
                for r in range(int(selector.n_rounds))
            ],
            "n_skipped": int(selector.n_skipped_),
        }
    )
    if config.cache:
        prefs.save(folder / "feedback.csv")
        with atomic_path(folder / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=2))
        write_card(folder / "card.json", entry)  # last: it marks the entry complete
    return prefs, summary, CacheInfo(key, False, folder if config.cache else None)  # type: ignore[return-value]


def fit_score_model(
    preferences: PreferenceDataset,
    seed: int = 0,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    **score_kwargs: Any,
) -> Any:
    """The score ensemble (default 7 x MR-exp, 200 epochs) fitted on the labeled pairs; cached by its inputs.

    The key holds every ``RewardEnsemble`` argument (defaults filled in), so ``sb3-pref augment`` and
    ``sb3-pref train`` share an entry whenever the dataset, the labels and the ensemble's settings agree.
    """
    kwargs = {**SCORE_DEFAULTS, **score_kwargs}
    kwargs.setdefault("random_state", seed)
    fp = dataset_fp or fingerprint_dataset(bound_dataset(preferences))
    return fit_cached("score", RewardEnsemble, kwargs, preferences, fp, cache, cache_root)[0]


def fit_reward_model(
    preferences: PreferenceDataset,
    reward: str = "mr-linear",
    seed: int = 0,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    **reward_kwargs: Any,
) -> Any:
    """The reward model ``reward`` (``sb3_pref.reward.REWARD_MODELS``: 3 x MR-linear, 3 x MR-exp, PT, or one you
    registered) trained from scratch on F_refined; cached by its inputs."""
    cls = REWARD_MODELS[reward]
    kwargs = {**reward_defaults(reward), **reward_kwargs}
    kwargs.setdefault("random_state", seed)
    fp = dataset_fp or fingerprint_dataset(bound_dataset(preferences))
    return fit_cached("reward", cls, kwargs, preferences, fp, cache, cache_root)[0]


def augment_preferences(
    preferences: PreferenceDataset | None,
    method: str = "cuda",
    score_model: Any = None,
    *,
    dataset: OfflineDataset | None = None,
    teacher_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    score_key: str | None = None,
    heatmap_path: str | os.PathLike | None = None,
    **augment_kwargs: Any,
) -> tuple[Any, PreferenceDataset, PreferenceDataset, dict[str, Any]]:
    """Run one augmenter (``sb3_pref.augment.AUGMENTERS``); returns ``(augmenter, F_aug, F_refined, diagnostics)``.

    A method that spends the label budget itself (LiRE, SeqRank: ``uses_teacher``) takes no labeled pairs.
    ``diagnostics`` holds the ground-truth agreement and the KL to random pairs of F_aug. On a cache hit the fitted
    augmenter is not rebuilt (``None`` in its place). The heatmap goes into the cache entry, or with
    ``cache=False`` to ``heatmap_path`` (if given).
    """
    out, _ = augment_cached(
        preferences, method, score_model, dataset=dataset, teacher_kwargs=teacher_kwargs, seed=seed, cache=cache,
        cache_root=cache_root, dataset_fp=dataset_fp, score_key=score_key, heatmap_path=heatmap_path,
        kwargs=augment_kwargs,
    )  # fmt: skip
    return out.augmenter, out.augmented, out.refined, out.diagnostics


def augment_cached(
    preferences: PreferenceDataset | None,
    method: str,
    score_model: Any,
    *,
    dataset: OfflineDataset | None,
    teacher_kwargs: dict[str, Any] | None,
    seed: int,
    cache: bool,
    cache_root: str | os.PathLike | None,
    dataset_fp: str | None,
    score_key: str | None,
    heatmap_path: str | os.PathLike | None,
    kwargs: dict[str, Any],
) -> tuple[Augmentation, CacheInfo]:
    """``augment_preferences`` with its cache entry (``augment/<key>/``: refined.csv, diagnostics.json, heatmap)."""
    cls = AUGMENTERS[method]
    ds = bound_dataset(preferences) if preferences is not None else dataset
    if ds is None:
        raise ValueError("augment_preferences needs preferences (bound to a dataset) or dataset=")
    if not cls.uses_teacher and preferences is None:
        raise ValueError(f"augment={method!r} needs labeled preferences")
    if not cls.uses_score_model and not cls.uses_teacher:  # "none": the labeled set unchanged
        assert preferences is not None
        return Augmentation(None, preferences.subset(np.zeros(len(preferences), dtype=bool)), preferences), CacheInfo()
    kwargs = dict(kwargs)
    kwargs.setdefault("random_state", seed)
    fp = dataset_fp or fingerprint_dataset(ds)
    labels_fp = None if preferences is None else fingerprint_preferences(preferences)
    # The teacher-driven methods depend on the teacher; the others on the score ensemble (through its key).
    source = [teacher_kwargs, code_fingerprint("sb3_pref.data")] if cls.uses_teacher else score_key
    key = cache_key("augment", method, fp, labels_fp, canonical_kwargs(cls, kwargs), source, class_fingerprint(cls))
    folder = cache_dir(cache_root) / "augment" / key
    entry = [folder / "refined.csv", folder / "diagnostics.json"]
    if cache and read_card(folder / "card.json", entry) is not None:
        refined = PreferenceDataset.load(folder / "refined.csv", ds)
        # F_refined = F_l followed by F_aug (LiRE / SeqRank: F_aug alone; their pairs' source has no "aug:").
        n_labeled = 0 if preferences is None else len(preferences)
        augmented = refined.subset(np.arange(n_labeled, len(refined)))
        diagnostics = json.loads((folder / "diagnostics.json").read_text())
        return Augmentation(None, augmented, refined, diagnostics), CacheInfo(key, True, folder)

    augmenter = cls(**kwargs)
    if cls.uses_teacher:
        augmenter.fit(preferences, dataset=ds, teacher=ScriptedTeacher(**(teacher_kwargs or {})))
    else:
        if score_model is None:
            raise ValueError(f"augment={method!r} needs a fitted score model (score_model=...)")
        augmenter.fit(preferences, score_model, dataset=ds)
    refined = augmenter.refined_.bind(ds)
    augmented = augmenter.pairs_.bind(ds)
    heatmap = folder / "heatmap.png" if cache else heatmap_path
    if heatmap is not None:
        Path(heatmap).parent.mkdir(parents=True, exist_ok=True)
    teacher = ScriptedTeacher(**(teacher_kwargs or {}))
    diagnostics = to_json(diagnose(augmenter, ds, teacher=teacher, heatmap_path=heatmap))
    if cache:
        refined.save(folder / "refined.csv")
        with atomic_path(folder / "diagnostics.json") as tmp:
            tmp.write_text(json.dumps(diagnostics, indent=2))
        write_card(folder / "card.json", entry)  # last: it marks the entry complete
    return Augmentation(augmenter, augmented, refined, diagnostics), CacheInfo(key, False, folder if cache else None)  # type: ignore[arg-type]


def bound_dataset(preferences: PreferenceDataset) -> OfflineDataset:
    return preferences.require_dataset()


# ---------------------------------------------------------------------------------------------- the stages
def dataset_stage(
    config: PipelineConfig, dataset: OfflineDataset | str | os.PathLike | None = None, trust_pickle: bool = False
) -> StageResult[OfflineDataset]:
    """The offline dataset: given, read from a file, or collected (and cached) with the ``data`` section."""
    ds, seconds = _timed(load_dataset, config.env, dataset, trust_pickle, **config.data.collect_kwargs())
    return StageResult("dataset", ds, seconds, info=f"{ds.n_episodes} episodes, {len(ds)} transitions")


def check_dataset_env(dataset: OfflineDataset, env_name: str, source: str | os.PathLike | None = None) -> None:
    """The dataset's observation and action widths against ``env_name``'s spaces, right after the dataset is read
    (before any stage trains on it); an env that cannot be built here is left to the caller to report."""
    try:
        env = make_env(env_name)
    except Exception:
        return
    try:
        spaces = {"observations": env.observation_space, "actions": env.action_space}
    finally:
        env.close()
    widths = {"observations": dataset.obs_dim, "actions": dataset.act_dim}
    for name, space in spaces.items():
        shape = getattr(space, "shape", None)
        if shape is not None and len(shape) == 1 and int(shape[0]) != widths[name]:
            raise DataError(
                f"width {widths[name]} does not match {env_name}'s {name[:-1]} "
                f"space of shape {tuple(shape)}; the dataset was made on another env",
                source, field=name,
            )  # fmt: skip


def labels_stage(
    config: PipelineConfig,
    dataset: OfflineDataset,
    preferences: PreferenceDataset | str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    trust_pickle: bool = False,
    allow_mismatch: bool = False,
) -> StageResult[PreferenceDataset | None]:
    """F_l: given pairs (bound to the dataset), a feedback file, OPRL's selection, or the scripted teacher's random
    pairs. None for the ground-truth reward (no labels needed) and for methods that spend the budget themselves."""
    fb = config.feedback
    t0 = time.perf_counter()
    if isinstance(preferences, (str, os.PathLike)):
        prefs = load_feedback(preferences, dataset, fb.segment_length, trust_pickle, allow_mismatch)
        return StageResult("labels", prefs, time.perf_counter() - t0,
                           info=f"{len(prefs)} pairs ({prefs.metadata.get('format')})")  # fmt: skip
    if isinstance(preferences, PreferenceDataset):
        return StageResult("labels", preferences.bind(dataset), time.perf_counter() - t0, info="given")
    if config.ground_truth or config.uses_teacher:
        return StageResult("labels", None, 0.0, info="none needed")
    if fb.query == "oprl":
        prefs, summary, cached = select_oprl_preferences(config, dataset, dataset_fp)
        result = StageResult("labels", prefs, time.perf_counter() - t0, cached.key, cached.hit, path=cached.path,
                             info=f"{len(prefs)} pairs" + (f"; cache hit {cached.path}" if cached.hit else ""))  # fmt: skip
        result.details["oprl"] = summary
        return result
    prefs = label_preferences(dataset, fb.n_feedback, fb.segment_length, fb.seed, fb.teacher_kwargs())
    return StageResult("labels", prefs, time.perf_counter() - t0, info=f"{len(prefs)} pairs")


def ranking_stage(config: PipelineConfig, dataset: OfflineDataset, dataset_fp: str) -> StageResult[Augmentation]:
    """For ``X+Y`` with a teacher-querying X (``lire+cuda``): X ranks segments with the label budget, and its
    pairs become the labeled set that Y augments."""
    first, _ = config.augmentation.parts()
    assert first is not None
    return _augment_stage("ranking", config, first, None, None, dataset, dataset_fp, None)


def score_stage(config: PipelineConfig, labels: PreferenceDataset, dataset_fp: str, verbose: int = 0) -> StageResult[Any]:
    """The score ensemble on the labeled pairs (``score`` section); cached."""
    kwargs = config.score_kwargs()
    if verbose:
        kwargs.setdefault("verbose", 1)  # an epoch progress bar; not part of the key
    (model, cached), seconds = _timed(
        fit_cached, "score", RewardEnsemble, kwargs, labels, dataset_fp, config.cache, config.cache_root
    )
    return StageResult("score", model, seconds, cached.key, cached.hit, _hit_info(cached), cached.fit_seconds, cached.path)


def augment_stage(
    config: PipelineConfig,
    labels: PreferenceDataset | None,
    score: StageResult[Any] | None,
    dataset: OfflineDataset,
    dataset_fp: str,
    heatmap_path: str | os.PathLike | None = None,
) -> StageResult[Augmentation]:
    """The augmenter (``augmentation`` section) on the labeled pairs with the score ensemble; cached."""
    _, last = config.augmentation.parts()
    result = _augment_stage("augment", config, last, labels, score, dataset, dataset_fp, heatmap_path)
    out = result.output
    summary = f"{len(out.augmented)} augmented, {len(out.refined)} in F_refined"
    if out.diagnostics.get("agreement") is not None:
        summary += f", agreement {out.diagnostics['agreement']:.3f}"
    if out.diagnostics.get("kl") is not None:
        summary += f", KL {out.diagnostics['kl']:.4f}"
    result.info = summary + (f"; {result.info}" if result.info else "")
    return result


def _augment_stage(
    name: str,
    config: PipelineConfig,
    method: str,
    labels: PreferenceDataset | None,
    score: StageResult[Any] | None,
    dataset: OfflineDataset,
    dataset_fp: str,
    heatmap_path: str | os.PathLike | None,
) -> StageResult[Augmentation]:
    (out, cached), seconds = _timed(
        augment_cached, labels, method, None if score is None else score.output, dataset=dataset,
        teacher_kwargs=config.feedback.teacher_kwargs(), seed=config.seed, cache=config.cache,
        cache_root=config.cache_root, dataset_fp=dataset_fp, score_key=None if score is None else score.key,
        heatmap_path=heatmap_path, kwargs=config.augmenter_kwargs(method),
    )  # fmt: skip
    return StageResult(name, out, seconds, cached.key, cached.hit, _hit_info(cached),
                       path=cached.path)  # fmt: skip


def reward_stage(config: PipelineConfig, refined: PreferenceDataset, dataset_fp: str, verbose: int = 0) -> StageResult[Any]:
    """The reward model (``reward`` section) trained from scratch on F_refined; cached."""
    assert config.reward is not None
    kwargs = config.reward_kwargs()
    if verbose and "verbose" in inspect_parameters(REWARD_MODELS[config.reward.model]):
        kwargs.setdefault("verbose", 1)
    cls = REWARD_MODELS[config.reward.model]
    (model, cached), seconds = _timed(fit_cached, "reward", cls, kwargs, refined, dataset_fp, config.cache, config.cache_root)
    return StageResult("reward", model, seconds, cached.key, cached.hit, _hit_info(cached), cached.fit_seconds, cached.path)


def relabel_stage(config: PipelineConfig, dataset: OfflineDataset, reward_model: Any) -> StageResult[np.ndarray]:
    """Every transition's reward under the learned model (``reward.normalize``: None or ``minmax``)."""
    assert config.reward is not None
    rewards, seconds = _timed(relabel, dataset, reward_model, normalize=config.reward.normalize)
    rewards = np.asarray(rewards, dtype=np.float32)
    return StageResult("relabel", rewards, seconds, info=f"reward range [{rewards.min():.3g}, {rewards.max():.3g}]")


def inspect_parameters(cls: Any) -> set[str]:
    import inspect

    return set(inspect.signature(cls).parameters)


def _hit_info(cached: CacheInfo) -> str:
    if cached.path is None:
        return ""
    return f"cache hit {cached.path}" if cached.hit else f"saved {cached.path}"
