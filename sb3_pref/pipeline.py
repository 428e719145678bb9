"""``make_pref_env``: the offline preference-based RL pipeline, stage by stage.

dataset -> labels (scripted teacher unless given) -> score ensemble (7 x MR-exp) -> augmentation (CUDA or a
baseline) -> reward model (3 x MR-linear from scratch on F_refined, MR-exp, PT, or the ground truth) -> relabeled
dataset, carried by a ``LearnedRewardWrapper`` around the evaluation env so that
``IQL("MlpPolicy", pref_env).learn()`` trains on it.

Each stage is a public function. The expensive ones (score ensemble, augmentation, reward model) are cached under
``$SB3_PREF_DATA/cache/<stage>/<key>``, where the key hashes everything the stage's output depends on: the dataset's
arrays, the labels and the hyperparameters.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
import pickle
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.utils import DataError, atomic_path, data_root

AUGMENT_METHODS = ("none", "cuda", "random", "confidence", "uncertainty", "bucket_confidence", "lire", "seqrank")
REWARD_MODELS = ("mr-linear", "mr-exp", "pt", "gt")
# How the labeled pairs are chosen: random training-split pairs, or OPRL's active selection (Shin et al. 2023).
QUERY_METHODS = ("random", "oprl")
# Augmenters that spend the label budget on teacher queries instead of using a score ensemble.
TEACHER_AUGMENTERS = ("lire", "seqrank")
# Bump when a stage's cached output format or meaning changes.
CACHE_VERSION = 1

# The paper's score function (Table 7): 7 x MR-exp, 200 epochs; its reward function: 3 x MR-linear.
SCORE_DEFAULTS: dict[str, Any] = {"kind": "exp", "n_members": 7, "n_epochs": 200}
REWARD_DEFAULTS: dict[str, dict[str, Any]] = {
    "mr-linear": {"kind": "linear", "n_members": 3, "n_epochs": 200},
    "mr-exp": {"kind": "exp", "n_members": 3, "n_epochs": 200},
    "pt": {},
}


@dataclass
class PipelineResult:
    """Every stage's output, for inspection: ``pref_env.get_wrapper_attr("pipeline")``."""

    env_name: str
    dataset: OfflineDataset
    preferences: PreferenceDataset | None = None
    score_model: Any = None
    augmenter: Any = None
    augmented: PreferenceDataset | None = None
    refined: PreferenceDataset | None = None
    reward_model: Any = None
    rewards: np.ndarray | None = None
    diagnostics: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    cache_hits: dict[str, bool] = field(default_factory=dict)
    cache_keys: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- progress and cache
class _Progress:
    """Prints one line per stage with its time, and records the times."""

    def __init__(self, verbose: int = 1, timings: dict[str, float] | None = None):
        self.verbose = verbose
        self.timings = {} if timings is None else timings

    @contextlib.contextmanager
    def stage(self, name: str, what: str) -> Iterator[dict[str, Any]]:
        note: dict[str, Any] = {}
        if self.verbose:
            print(f"[sb3-pref] {name}: {what} ...", flush=True)
        t0 = time.perf_counter()
        yield note
        seconds = time.perf_counter() - t0
        self.timings[name] = seconds
        if self.verbose:
            extra = f" ({note['info']})" if note.get("info") else ""
            print(f"[sb3-pref] {name}: done in {seconds:.1f} s{extra}", flush=True)


def fingerprint_dataset(dataset: OfflineDataset) -> str:
    """Hash of the dataset's arrays (ground-truth rewards included: the teacher's labels depend on them)."""
    h = hashlib.sha256()
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode_starts"):
        arr = np.ascontiguousarray(getattr(dataset, name))
        h.update(f"{name}{arr.dtype}{arr.shape}".encode())
        h.update(arr.data)
    return h.hexdigest()[:20]


def fingerprint_preferences(preferences: PreferenceDataset) -> str:
    """Hash of the pair table (indices, lengths, labels and sources)."""
    h = hashlib.sha256()
    for name in ("episode_1", "start_1", "length_1", "episode_2", "start_2", "length_2", "mu"):
        h.update(np.ascontiguousarray(getattr(preferences, name)).data)
    h.update("\x1f".join(map(str, preferences.source)).encode())
    return h.hexdigest()[:20]


def cache_key(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable parts."""
    text = json.dumps([CACHE_VERSION, *parts], sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


_CODE_FINGERPRINTS: dict[str, str] = {}


def code_fingerprint(package: str) -> str:
    """Hash of the source files of a stage's package (e.g. ``sb3_pref.reward``), so that a change to the code that
    produced a cached output invalidates it."""
    if package not in _CODE_FINGERPRINTS:
        import importlib.util

        spec = importlib.util.find_spec(package)
        folders = list(spec.submodule_search_locations or []) if spec is not None else []
        h = hashlib.sha256()
        for folder in folders:
            for path in sorted(Path(folder).rglob("*.py")):
                h.update(path.relative_to(folder).as_posix().encode())
                h.update(path.read_bytes())
        _CODE_FINGERPRINTS[package] = h.hexdigest()[:16]
    return _CODE_FINGERPRINTS[package]


def cache_dir(root: str | os.PathLike | None = None) -> Path:
    """The stage cache: ``$SB3_PREF_DATA/cache`` unless ``root`` is given."""
    return Path(root) if root is not None else data_root() / "cache"


def _save_model(model: Any, path: Path) -> None:
    # The models' save() methods write atomically (a temp file renamed into place).
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)


# ---------------------------------------------------------------------------------------------- stage 1: dataset
def load_dataset(
    env_name: str, dataset: OfflineDataset | str | os.PathLike | None = None, **data_kwargs: Any
) -> OfflineDataset:
    """The offline dataset: given, read from a file (.npz native, .pkl LiRE, .hdf5/.h5 D4RL, a Minari folder),
    or collected (and cached) by ``collect_dataset(env_name, **data_kwargs)``."""
    if isinstance(dataset, OfflineDataset):
        return dataset
    if dataset is None:
        from sb3_pref.data.collect import collect_dataset

        kwargs = {k: v for k, v in data_kwargs.items() if v is not None}
        return collect_dataset(env_name, **kwargs)
    path = Path(dataset)
    if not path.exists():
        raise DataError("dataset file not found", path)
    if path.is_dir():
        return OfflineDataset.from_minari(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return OfflineDataset.load(path)
    if suffix in (".pkl", ".pickle"):
        return OfflineDataset.from_lire(path)
    if suffix in (".hdf5", ".h5"):
        return OfflineDataset.from_d4rl(path)
    raise DataError(
        f"unknown dataset file type {suffix!r}; expected .npz, .pkl (LiRE), .hdf5/.h5 (D4RL) or a Minari folder", path
    )


# ---------------------------------------------------------------------------------------------- stage 2: labels
def detect_feedback_format(path: str | os.PathLike) -> str:
    """The label format of a feedback file: ``native`` (.csv/.parquet), ``lire_txt``, ``lire_rlt``, ``uni_rlhf`` or ``pt``.

    Decided by extension, then by content (a CSV header, ``idx idx label`` lines, ``g [..]`` lines, pickle keys).
    """
    path = Path(path)
    if not path.exists():
        raise DataError("feedback file not found", path)
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        return "native"
    if suffix in (".pkl", ".pickle"):
        return _pickle_label_format(path)
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if head.startswith(b"\x80"):  # a pickle, whatever its name
        return _pickle_label_format(path)
    try:
        text = head.decode("utf-8")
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


def _pickle_label_format(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            obj = pickle.load(fh)
    except Exception as exc:
        raise DataError(f"not a readable pickle ({exc})", path) from exc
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


def load_feedback(path: str | os.PathLike, dataset: OfflineDataset, segment_length: int = 25) -> PreferenceDataset:
    """Read human (or any) labels in an importable format, checked against ``dataset`` and bound to it."""
    fmt = detect_feedback_format(path)
    if fmt == "native":
        prefs = PreferenceDataset.load(path, dataset)
    elif fmt == "lire_txt":
        prefs = PreferenceDataset.from_lire_txt(path, dataset, segment_length=segment_length)
    elif fmt == "lire_rlt":
        prefs = PreferenceDataset.from_lire_rlt(path, dataset, segment_length=segment_length)
    elif fmt == "uni_rlhf":
        prefs = PreferenceDataset.from_uni_rlhf(path, dataset, segment_length=segment_length)
    else:
        prefs = PreferenceDataset.from_pt(path, dataset, segment_length=segment_length)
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
    from sb3_pref.data.teacher import ScriptedTeacher

    teacher = ScriptedTeacher(**(teacher_kwargs or {}))
    return teacher.sample(dataset, n_pairs=n_feedback, segment_length=segment_length, seed=seed)


def check_oprl_kwargs(n_feedback: int, segment_length: int = 25, **oprl_kwargs: Any) -> None:
    """Raise ``ValueError`` for OPRL settings ``select_oprl_preferences`` would reject (cheap; before any long stage)."""
    from sb3_pref.reward.active import OPRLQuerySelector

    own = set(inspect.signature(OPRLQuerySelector).parameters) - {"n_feedback", "segment_length", "random_state"}
    unknown = sorted(set(oprl_kwargs) - own)
    if unknown:
        raise ValueError(f"unknown OPRL setting(s) {unknown}; OPRLQuerySelector takes {sorted(own)}")
    ensemble = oprl_kwargs.get("ensemble_kwargs") or {}
    if ensemble:
        from sb3_pref.reward.ensemble import RewardEnsemble

        allowed = set(inspect.signature(RewardEnsemble).parameters) - {"self", "random_state"}
        bad = sorted(set(ensemble) - allowed)
        if bad:
            raise ValueError(f"unknown OPRL ensemble_kwargs {bad}; RewardEnsemble takes {sorted(allowed)}")
    OPRLQuerySelector(n_feedback=n_feedback, segment_length=segment_length, **oprl_kwargs)._check_params()


def select_oprl_preferences(
    dataset: OfflineDataset,
    n_feedback: int = 500,
    segment_length: int = 25,
    seed: int = 0,
    teacher_kwargs: dict[str, Any] | None = None,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    _note: dict[str, Any] | None = None,
    **oprl_kwargs: Any,
) -> tuple[PreferenceDataset, dict[str, Any]]:
    """``n_feedback`` pairs chosen by OPRL's disagreement rounds and labeled by the scripted teacher (source
    ``"oprl"``), with a summary of the rounds; cached by the dataset, budget, seed, teacher and OPRL settings.

    ``oprl_kwargs`` go to ``OPRLQuerySelector`` (``n_rounds``, ``pool_size``, ``split``, ``ensemble_kwargs``).
    """
    from sb3_pref.data.teacher import ScriptedTeacher
    from sb3_pref.reward.active import OPRLQuerySelector

    check_oprl_kwargs(n_feedback, segment_length, **oprl_kwargs)
    params = OPRLQuerySelector(n_feedback=n_feedback, segment_length=segment_length, random_state=seed, **oprl_kwargs)
    params_dict = params.get_params()
    teacher_kwargs = dict(teacher_kwargs or {})
    fp = dataset_fp or fingerprint_dataset(dataset)
    code = [code_fingerprint("sb3_pref.reward"), code_fingerprint("sb3_pref.data")]
    key = cache_key("labels", "oprl", fp, params_dict, teacher_kwargs, code)
    folder = cache_dir(cache_root) / "labels" / key
    note = {} if _note is None else _note
    note["key"], note["hit"] = key, False
    if cache and (folder / "summary.json").exists() and (folder / "feedback.csv").exists():
        note["info"], note["hit"] = f"cache hit {folder}", True
        prefs = PreferenceDataset.load(folder / "feedback.csv", dataset)
        return prefs, json.loads((folder / "summary.json").read_text())
    selector = params.fit(dataset, ScriptedTeacher(**teacher_kwargs))
    prefs = selector.preferences_.bind(dataset)
    rounds = selector.round_
    summary = _json_ready(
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
    if cache:
        prefs.save(folder / "feedback.csv")
        with atomic_path(folder / "summary.json") as tmp:  # written last: it marks the entry complete
            tmp.write_text(json.dumps(summary, indent=2))
        note["info"] = f"saved {folder}"
    return prefs, summary


def _check_query(
    query: str,
    oprl_kwargs: dict[str, Any] | None,
    preferences: Any,
    augment: str,
    reward: str | None,
    n_feedback: int,
    segment_length: int,
    score_kwargs: dict[str, Any] | None,
) -> dict[str, Any] | None:
    """Check the query settings before any stage runs; returns OPRL's kwargs with the ensemble default filled in."""
    _check_choice("query", query, QUERY_METHODS)
    if query != "oprl":
        if oprl_kwargs:
            raise ValueError("oprl_kwargs apply only with query='oprl'")
        return None
    if reward == "gt":
        return None  # the oracle uses no labels
    if preferences is not None:
        raise ValueError("query='oprl' selects and labels its own pairs; it cannot use given preferences")
    if augment in TEACHER_AUGMENTERS:
        raise ValueError(f"query='oprl' cannot be combined with augment={augment!r}, which spends the label budget itself")
    kwargs = _oprl_ensemble_default(oprl_kwargs or {}, score_kwargs)
    check_oprl_kwargs(n_feedback, segment_length, **kwargs)
    return kwargs


def _oprl_ensemble_default(oprl_kwargs: dict[str, Any], score_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """OPRL's disagreement ensemble defaults to the score ensemble's settings (both are 7 x MR-exp)."""
    out = dict(oprl_kwargs)
    if out.get("ensemble_kwargs") is None:
        ensemble = {**SCORE_DEFAULTS, **(score_kwargs or {})}
        ensemble.pop("random_state", None)
        out["ensemble_kwargs"] = ensemble
    return out


# ---------------------------------------------------------------------------------------------- stages 3 and 5: models
def _model_kwargs(reward: str, seed: int, overrides: dict[str, Any] | None) -> dict[str, Any]:
    kwargs = dict(REWARD_DEFAULTS[reward])
    kwargs.update(overrides or {})
    kwargs.setdefault("random_state", seed)
    return kwargs


# Constructor arguments that change what is printed, not what is fitted: left out of the cache keys.
_KEY_IGNORED = frozenset({"verbose", "progress", "progress_bar"})


def _canonical_kwargs(cls: Any, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with every other constructor argument of ``cls`` at its default, for a cache key: the same model
    gets the same key whether a default was spelled out (``sb3-pref train``'s YAML lists ``learning_rate`` and
    ``batch_size``) or left out (``sb3-pref augment`` does not)."""
    params = inspect.signature(cls).parameters.values()
    full = {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}
    full.update(kwargs)
    if "precision" in full:  # what runs, not what was asked: "auto" is bf16 on one machine and fp32 on another
        from sb3_pref.precision import resolve_precision
        from sb3_pref.reward._common import resolve_device

        full["precision"] = resolve_precision(full["precision"], resolve_device(full.get("device", "cpu")))
    return {k: v for k, v in full.items() if k not in _KEY_IGNORED}


def _fit_cached(
    stage: str,
    cls: Any,
    kwargs: dict[str, Any],
    preferences: PreferenceDataset,
    dataset_fp: str,
    cache: bool,
    root: str | os.PathLike | None,
    note: dict[str, Any],
) -> Any:
    """``cls(**kwargs).fit(preferences)``, or ``cls.load`` of the cache entry; the key holds every constructor
    argument of ``cls`` (``_canonical_kwargs``). ``note`` gets ``key``, ``hit``, ``path`` and ``fit_seconds`` (the
    fit's time; on a hit the time of the fit that wrote the entry, read from the entry's ``<key>.json``, or None for
    an entry written before that file existed)."""
    params = _canonical_kwargs(cls, kwargs)
    key = cache_key(stage, dataset_fp, fingerprint_preferences(preferences), params, code_fingerprint("sb3_pref.reward"))
    note["key"] = key
    path = cache_dir(root) / stage / f"{key}.pt"
    meta_path = path.with_suffix(".json")
    note["path"] = path
    if cache and path.exists():
        note["info"] = f"cache hit {path}"
        note["hit"] = True
        try:
            note["fit_seconds"] = json.loads(meta_path.read_text()).get("fit_seconds")
        except (OSError, ValueError):
            note["fit_seconds"] = None
        return cls.load(path)
    t0 = time.perf_counter()
    model = cls(**kwargs).fit(preferences)
    note["fit_seconds"] = time.perf_counter() - t0
    note["hit"] = False
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(meta_path) as tmp:  # before the model: the .pt file marks the entry complete
            tmp.write_text(json.dumps({"fit_seconds": note["fit_seconds"], "n_pairs": len(preferences)}) + "\n")
        _save_model(model, path)
        note["info"] = f"saved {path}"
    return model


def fit_score_model(
    preferences: PreferenceDataset,
    seed: int = 0,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    _note: dict[str, Any] | None = None,
    **score_kwargs: Any,
) -> Any:
    """The score ensemble (default 7 x MR-exp, 200 epochs) fitted on the labeled pairs; cached by its inputs.

    The key holds every ``RewardEnsemble`` argument (defaults filled in), so ``sb3-pref augment`` and
    ``sb3-pref train`` share an entry whenever the dataset, the labels and the ensemble's settings agree.
    ``_note`` (a dict) gets ``key``, ``hit``, ``path`` and ``fit_seconds``.
    """
    from sb3_pref.reward.ensemble import RewardEnsemble

    kwargs = dict(SCORE_DEFAULTS)
    kwargs.update(score_kwargs)
    kwargs.setdefault("random_state", seed)
    dataset = _bound(preferences)
    fp = dataset_fp or fingerprint_dataset(dataset)
    note = {} if _note is None else _note
    return _fit_cached("score", RewardEnsemble, kwargs, preferences, fp, cache, cache_root, note)


def fit_reward_model(
    preferences: PreferenceDataset,
    reward: str = "mr-linear",
    seed: int = 0,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    dataset_fp: str | None = None,
    _note: dict[str, Any] | None = None,
    **reward_kwargs: Any,
) -> Any:
    """The reward model trained from scratch on F_refined: 3 x MR-linear, 3 x MR-exp or PT; cached by its inputs."""
    _check_choice("reward", reward, [r for r in REWARD_MODELS if r != "gt"])
    kwargs = _model_kwargs(reward, seed, reward_kwargs)
    dataset = _bound(preferences)
    fp = dataset_fp or fingerprint_dataset(dataset)
    note = {} if _note is None else _note
    if reward == "pt":
        from sb3_pref.reward.pt import PTReward as cls
    else:
        from sb3_pref.reward.ensemble import RewardEnsemble as cls
    return _fit_cached("reward", cls, kwargs, preferences, fp, cache, cache_root, note)


# ---------------------------------------------------------------------------------------------- stage 4: augmentation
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
    _note: dict[str, Any] | None = None,
    **augment_kwargs: Any,
) -> tuple[Any, PreferenceDataset, PreferenceDataset, dict[str, Any]]:
    """Run an augmenter; returns ``(augmenter, F_aug, F_refined, diagnostics)``.

    ``lire`` and ``seqrank`` take no labeled pairs: they spend their own budget (``n_queries``) on scripted-teacher
    queries. ``diagnostics`` holds the ground-truth agreement and the KL to random pairs of F_aug
    (``sb3_pref.augment.diagnostics.diagnose``). On a cache hit the fitted augmenter is not rebuilt (``None`` is
    returned in its place); its pairs and diagnostics are. The heatmap goes into the cache entry; with
    ``cache=False`` to ``heatmap_path`` (if given). ``_note`` gets ``hit`` and ``folder`` (the cache entry).
    """
    _check_choice("augment", method, AUGMENT_METHODS)
    uses_teacher = method in TEACHER_AUGMENTERS
    if preferences is not None:
        ds = _bound(preferences)
    elif dataset is not None:
        ds = dataset
    else:
        raise ValueError("augment_preferences needs preferences (bound to a dataset) or dataset=")
    if not uses_teacher and preferences is None:
        raise ValueError(f"augment={method!r} needs labeled preferences")
    note = {} if _note is None else _note
    note["hit"] = False
    if method == "none":
        assert preferences is not None
        return None, preferences.subset(np.zeros(len(preferences), dtype=bool)), preferences, {}
    kwargs = method_kwargs(method, dict(augment_kwargs))
    kwargs.setdefault("random_state", seed)
    fp = dataset_fp or fingerprint_dataset(ds)
    labels_fp = None if preferences is None else fingerprint_preferences(preferences)
    # The teacher-driven methods depend on the teacher; the others on the score ensemble (through its key).
    source = [teacher_kwargs, code_fingerprint("sb3_pref.data")] if uses_teacher else score_key
    # Every augmenter argument in the key (defaults filled in), so that a default spelled out or left out
    # (sb3-pref augment passes tau, the zoo's YAML does not) gives the same entry.
    key_kwargs = _canonical_kwargs(augmenter_classes()[method], kwargs)
    key = cache_key("augment", method, fp, labels_fp, key_kwargs, source, code_fingerprint("sb3_pref.augment"))
    folder = cache_dir(cache_root) / "augment" / key
    note["folder"], note["key"] = folder, key
    if cache and (folder / "diagnostics.json").exists() and (folder / "refined.csv").exists():
        note["info"] = f"cache hit {folder}"
        note["hit"] = True
        refined = PreferenceDataset.load(folder / "refined.csv", ds)
        # F_refined = F_l followed by F_aug (LiRE / SeqRank: F_aug alone; their pairs' source has no "aug:").
        n_labeled = 0 if preferences is None else len(preferences)
        augmented = refined.subset(np.arange(n_labeled, len(refined)))
        diagnostics = json.loads((folder / "diagnostics.json").read_text())
        return None, augmented, refined, diagnostics

    from sb3_pref.augment import make_augmenter
    from sb3_pref.augment.diagnostics import diagnose
    from sb3_pref.data.teacher import ScriptedTeacher

    augmenter = make_augmenter(method, **kwargs)
    if uses_teacher:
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
    diagnostics = _json_ready(diagnose(augmenter, ds, teacher=ScriptedTeacher(**(teacher_kwargs or {})), heatmap_path=heatmap))
    if cache:
        refined.save(folder / "refined.csv")
        with atomic_path(folder / "diagnostics.json") as tmp:  # written last: it marks the entry complete
            tmp.write_text(json.dumps(diagnostics, indent=2))
        note["info"] = f"saved {folder}"
    return augmenter, augmented, refined, diagnostics


def stage_seconds(
    diagnostics: dict[str, Any],
    score_note: dict[str, Any] | None,
    score_seconds: float | None,
    augment_note: dict[str, Any],
    augment_seconds: float,
) -> dict[str, Any]:
    """The timing keys added to an augmentation's diagnostics (``sb3-pref augment`` and the pipeline's augment stage).

    ``score_cache_hit`` (None: no score ensemble from the cache, e.g. LiRE / SeqRank or ``--score-model FILE``),
    ``score_fit_seconds`` (the ensemble's fit; on a hit, the fit that wrote the cache entry), ``score_seconds`` (this
    run's wall time getting the ensemble: the fit, or the load on a hit), ``augment_cache_hit``, ``augment_seconds``
    (this run's wall time in the augmentation stage: augmenter, diagnostics, heatmap; the load on a hit) and
    ``seconds_from_scratch`` (``score_fit_seconds`` + ``seconds``, the augmenter's own time: what the
    augmentation costs without any cache; None when the fit time is unknown). ``seconds`` keeps its meaning.
    """
    hit = score_note.get("hit") if score_note else None
    fit = score_note.get("fit_seconds") if score_note else None
    own = diagnostics.get("seconds")
    own = None if own is None or not np.isfinite(own) else float(own)
    if not score_note:
        from_scratch = own
    else:
        from_scratch = None if fit is None or own is None else float(fit) + own
    return {
        "score_cache_hit": hit,
        "score_fit_seconds": None if fit is None else float(fit),
        "score_seconds": None if score_seconds is None else float(score_seconds),
        "augment_cache_hit": bool(augment_note.get("hit")),
        "augment_seconds": float(augment_seconds),
        "seconds_from_scratch": from_scratch,
    }


def augmenter_classes() -> dict[str, Any]:
    """Augmenter name -> class (``sb3_pref.augment.AUGMENTERS``)."""
    from sb3_pref.augment import AUGMENTERS

    return dict(AUGMENTERS)


def method_kwargs(method: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` without the keys that only other augmenters take (e.g. ``z`` for ``confidence``), so one dict
    of augmentation settings serves every method; a key no augmenter takes is kept (and fails loudly)."""
    classes = augmenter_classes()
    own = set(inspect.signature(classes[method]).parameters)
    others = {p for name, cls in classes.items() if name != method for p in inspect.signature(cls).parameters}
    return {k: v for k, v in kwargs.items() if k in own or k not in others}


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        return None if not np.isfinite(value) else float(value)
    return value


# ---------------------------------------------------------------------------------------------- the whole pipeline
def run_pipeline(
    env_name: str,
    dataset: OfflineDataset | str | os.PathLike | None = None,
    preferences: PreferenceDataset | str | os.PathLike | None = None,
    augment: str = "cuda",
    reward: str | None = "mr-linear",
    seed: int | None = None,
    *,
    n_feedback: int = 500,
    segment_length: int = 25,
    feedback_seed: int = 0,
    data_kwargs: dict[str, Any] | None = None,
    teacher_kwargs: dict[str, Any] | None = None,
    score_kwargs: dict[str, Any] | None = None,
    augment_kwargs: dict[str, Any] | None = None,
    reward_kwargs: dict[str, Any] | None = None,
    normalize: str | None = None,
    cache: bool = True,
    cache_root: str | os.PathLike | None = None,
    verbose: int = 1,
    relabel_rewards: bool = True,
    query: str = "random",
    oprl_kwargs: dict[str, Any] | None = None,
) -> PipelineResult:
    """Every stage up to the relabeled rewards; ``make_pref_env`` wraps the result around the evaluation env.

    ``seed`` (None means 0) seeds the score ensemble, the augmenter and the reward model; the dataset and the
    labeled pairs have their own seeds (``data_kwargs["seed"]``, ``feedback_seed``) so that every method and seed
    of a benchmark sees the same data and labels, as in the paper. ``lire`` and ``seqrank`` spend the label budget
    (``n_feedback`` teacher queries) themselves. With ``relabel_rewards=False`` the last stage is left to
    ``wrap_env`` (the wrapper relabels the dataset once, for ``get_dataset()``). ``reward=None`` stops after the
    augmentation (for reward-free learners such as IPL and DPPO, which take ``result.refined`` directly).
    ``query="oprl"`` chooses the labeled pairs with OPRL's active selection under the same budget
    (``select_oprl_preferences``; ``oprl_kwargs`` for ``OPRLQuerySelector``, whose ensemble defaults to the score
    ensemble's settings) instead of random pairs; the later stages are unchanged. ``reward="gt"`` ignores it.
    """
    _check_choice("augment", augment, AUGMENT_METHODS)
    if reward is not None:
        _check_choice("reward", reward, REWARD_MODELS)
    if normalize not in (None, "minmax"):
        raise ValueError(f"normalize must be None or 'minmax', got {normalize!r}")
    if augment in TEACHER_AUGMENTERS and preferences is not None and reward != "gt":
        raise ValueError(f"augment={augment!r} spends the label budget on scripted-teacher queries; it takes no preferences")
    oprl_kwargs = _check_query(query, oprl_kwargs, preferences, augment, reward, n_feedback, segment_length, score_kwargs)
    seed = 0 if seed is None else int(seed)
    teacher_kwargs = dict(teacher_kwargs or {})
    teacher_kwargs.setdefault("segment_length", segment_length)
    progress = _Progress(verbose)
    result = PipelineResult(env_name=env_name, dataset=None, timings=progress.timings)  # type: ignore[arg-type]
    result.config = {
        "env": env_name, "augment": augment, "reward": reward, "seed": seed, "n_feedback": n_feedback,
        "segment_length": segment_length, "feedback_seed": feedback_seed, "data_kwargs": data_kwargs or {},
        "teacher_kwargs": teacher_kwargs, "score_kwargs": score_kwargs or {}, "augment_kwargs": augment_kwargs or {},
        "reward_kwargs": reward_kwargs or {}, "normalize": normalize, "query": query, "oprl_kwargs": oprl_kwargs or {},
    }  # fmt: skip

    if isinstance(dataset, OfflineDataset):
        ds = dataset
    else:
        what = "loading" if dataset is not None else f"collecting or loading the cached {env_name} dataset"
        with progress.stage("dataset", what) as note:
            ds = load_dataset(env_name, dataset, **(data_kwargs or {}))
            note["info"] = f"{ds.n_episodes} episodes, {len(ds)} transitions"
    result.dataset = ds
    # Labels given as a file are checked against the dataset before any long stage starts.
    if isinstance(preferences, (str, os.PathLike)):
        with progress.stage("labels", f"reading {preferences}") as note:
            prefs = load_feedback(preferences, ds, segment_length)
            note["info"] = f"{len(prefs)} pairs ({prefs.metadata.get('format')})"
    elif isinstance(preferences, PreferenceDataset):
        prefs = preferences.bind(ds)
    else:
        prefs = None

    if reward == "gt":
        result.preferences = prefs
        if relabel_rewards:
            result.rewards = ds.rewards.copy()
        return result

    teacher_augment = augment in TEACHER_AUGMENTERS
    fp = fingerprint_dataset(ds)
    common = {"cache": cache, "cache_root": cache_root, "dataset_fp": fp}
    query_summary = None
    if oprl_kwargs is not None:
        n_rounds = oprl_kwargs.get("n_rounds", 5)
        what = f"OPRL selects {n_feedback} pairs of {segment_length} steps in {n_rounds} rounds"
        with progress.stage("labels", what) as note:
            prefs, query_summary = select_oprl_preferences(
                ds, n_feedback, segment_length, feedback_seed, teacher_kwargs, _note=note, **common, **oprl_kwargs
            )
            result.cache_hits["labels"] = note["hit"]
            note["info"] = f"{len(prefs)} pairs" + (f"; {note['info']}" if note.get("info") else "")
    elif prefs is None and not teacher_augment:
        with progress.stage("labels", f"scripted teacher labels {n_feedback} pairs of {segment_length} steps") as note:
            prefs = label_preferences(ds, n_feedback, segment_length, feedback_seed, teacher_kwargs)
            note["info"] = f"{len(prefs)} pairs"

    score_key = None
    score_note: dict[str, Any] = {}
    if augment != "none" and not teacher_augment:
        assert prefs is not None
        skw = _with_progress(score_kwargs, verbose)
        with progress.stage("score", _describe_ensemble({**SCORE_DEFAULTS, **skw}, "score ensemble")) as note:
            result.score_model = fit_score_model(prefs, seed, _note=note, **common, **skw)
            result.cache_hits["score"] = note["hit"]
            result.cache_keys["score"] = note.get("key")
            score_key = note["key"]
        score_note = note

    akw = dict(augment_kwargs or {})
    if augment != "none":
        akw.setdefault("segment_length", segment_length)
    if teacher_augment:
        akw.setdefault("n_queries", n_feedback)
    what = f"{augment} augmentation" + (f" ({akw['n_queries']} teacher queries)" if teacher_augment else "")
    with progress.stage("augment", what) as note:
        aug, augmented, refined, diagnostics = augment_preferences(
            prefs, augment, result.score_model, dataset=ds, teacher_kwargs=teacher_kwargs, seed=seed,
            score_key=score_key, _note=note, **common, **akw,
        )  # fmt: skip
        result.cache_hits["augment"] = note["hit"]
        result.cache_keys["augment"] = note.get("key")
        summary = f"{len(augmented)} augmented, {len(refined)} in F_refined"
        if diagnostics.get("agreement") is not None:
            summary += f", agreement {diagnostics['agreement']:.3f}"
        if diagnostics.get("kl") is not None:
            summary += f", KL {diagnostics['kl']:.4f}"
        note["info"] = summary + (f"; {note['info']}" if note.get("info") else "")
    result.preferences = refined if teacher_augment else prefs
    if augment != "none":
        timing = stage_seconds(diagnostics, score_note, progress.timings.get("score"), note, progress.timings["augment"])
        diagnostics = {**diagnostics, **timing}
    result.augmenter, result.augmented, result.refined, result.diagnostics = aug, augmented, refined, diagnostics
    if query_summary is not None:
        result.diagnostics = {**diagnostics, "oprl": query_summary}

    if reward is None:
        return result
    rkw = _with_progress(reward_kwargs, verbose)
    with progress.stage("reward", _describe_ensemble({**REWARD_DEFAULTS[reward], **rkw}, f"{reward} reward model")) as note:
        result.reward_model = fit_reward_model(refined, reward, seed, _note=note, **common, **rkw)
        result.cache_hits["reward"] = note["hit"]
        result.cache_keys["reward"] = note.get("key")

    if not relabel_rewards:
        return result
    with progress.stage("relabel", f"relabeling {len(ds)} transitions") as note:
        from sb3_pref.reward.relabel import relabel

        result.rewards = np.asarray(relabel(ds, result.reward_model, normalize=normalize), dtype=np.float32)
        note["info"] = f"reward range [{result.rewards.min():.3g}, {result.rewards.max():.3g}]"
    return result


def make_pref_env(
    env_name: str,
    dataset: OfflineDataset | str | os.PathLike | None = None,
    preferences: PreferenceDataset | str | os.PathLike | None = None,
    augment: str = "cuda",
    reward: str = "mr-linear",
    seed: int | None = None,
    *,
    env_kwargs: dict[str, Any] | None = None,
    **kwargs: Any,
) -> Any:
    """Run the pipeline and return a ``LearnedRewardWrapper`` around ``make_env(env_name, seed)`` that carries the
    relabeled dataset (``get_dataset()``) and the stage outputs (``get_wrapper_attr("pipeline")``, a
    ``PipelineResult``).

    ``augment="none"`` is the MR-linear baseline; ``reward="gt"`` the ground-truth oracle. Further keyword
    arguments go to ``run_pipeline`` (``n_feedback``, ``query``, ``score_kwargs``, ``augment_kwargs``, ``reward_kwargs``,
    ``cache``, ``verbose``, ...).
    """
    from sb3_pref.envs.make import make_env

    # An unknown env name fails here, before any long stage.
    env = make_env(env_name, seed=seed, **(env_kwargs or {}))
    try:
        result = run_pipeline(env_name, dataset, preferences, augment, reward, seed, relabel_rewards=False, **kwargs)
        pref_env = wrap_env(env, result, verbose=kwargs.get("verbose", 1))
    except BaseException:
        env.close()
        raise
    return pref_env


def wrap_env(env: Any, result: PipelineResult, verbose: int = 1) -> Any:
    """A ``LearnedRewardWrapper`` around ``env`` carrying ``result``'s dataset, reward model and stage outputs.

    Unless ``result.rewards`` is already set, the wrapper relabels the dataset here (the "relabel" stage) and
    ``result.rewards`` is its ``get_dataset()["rewards"]``.
    """
    from sb3_pref.envs.wrappers import LearnedRewardWrapper

    pref_env = LearnedRewardWrapper(env, result.reward_model, dataset=result.dataset, **_wrapper_kwargs(result))
    pref_env.pipeline = result
    if result.rewards is None:
        progress = _Progress(verbose, result.timings)
        with progress.stage("relabel", f"relabeling {len(result.dataset)} transitions") as note:
            result.rewards = np.asarray(pref_env.get_dataset()["rewards"], dtype=np.float32)
            note["info"] = f"reward range [{result.rewards.min():.3g}, {result.rewards.max():.3g}]"
    return pref_env


def _wrapper_kwargs(result: PipelineResult) -> dict[str, Any]:
    normalize = result.config.get("normalize")
    if normalize is None:
        return {}
    from sb3_pref.envs.wrappers import LearnedRewardWrapper

    if "normalize" in inspect.signature(LearnedRewardWrapper).parameters:
        return {"normalize": normalize}
    return {}


# ---------------------------------------------------------------------------------------------- helpers
def _bound(preferences: PreferenceDataset) -> OfflineDataset:
    if preferences.dataset is None:
        raise DataError("preferences are not bound to an OfflineDataset; call .bind(dataset) first")
    return preferences.dataset


def _check_choice(name: str, value: str, choices: Any) -> None:
    if value not in choices:
        import difflib

        close = difflib.get_close_matches(str(value), list(choices), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown {name} {value!r}{hint}; choose one of {', '.join(choices)}")


def _with_progress(kwargs: dict[str, Any] | None, verbose: int) -> dict[str, Any]:
    """A model's kwargs with a progress bar over epochs when the pipeline is verbose (``verbose`` is not part of
    the cache key)."""
    out = dict(kwargs or {})
    if verbose:
        out.setdefault("verbose", 1)
    return out


def _describe_ensemble(kwargs: dict[str, Any], what: str) -> str:
    if "n_members" in kwargs and "kind" in kwargs:
        return f"{what}: {kwargs['n_members']} x MR-{kwargs['kind']}, {kwargs.get('n_epochs', '?')} epochs"
    return what


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `sb3-pref train` or sb3_pref.make_pref_env")
