"""``Pipeline``: the stages in order, and ``make_pref_env``, which wraps the result around the evaluation env.

    dataset -> labels (scripted teacher unless given) -> score ensemble (7 x MR-exp) -> augmentation (CUDA or a
    baseline) -> reward model (3 x MR-linear from scratch on F_refined, MR-exp, PT, or the ground truth) ->
    relabeled dataset

``make_pref_env``, ``sb3-pref train`` / ``zoo/train.py``, ``sb3-pref augment``, ``sb3-pref label`` and
``zoo/benchmark.py`` all build a ``PipelineConfig`` and run these stages through ``Pipeline``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.envs.make import make_env
from sb3_pref.envs.wrappers import LearnedRewardWrapper
from sb3_pref.pipeline import stages
from sb3_pref.pipeline.cache import clean_cache, fingerprint_dataset
from sb3_pref.pipeline.config import PipelineConfig, from_kwargs
from sb3_pref.pipeline.stages import Augmentation, StageResult

STAGES = ("dataset", "labels", "ranking", "score", "augment", "reward", "relabel")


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
    config: PipelineConfig | None = None
    stages: dict[str, StageResult[Any]] = field(default_factory=dict)

    @property
    def timings(self) -> dict[str, float]:
        return {name: r.seconds for name, r in self.stages.items()}

    @property
    def cache_hits(self) -> dict[str, bool]:
        return {name: bool(r.hit) for name, r in self.stages.items() if r.hit is not None}

    @property
    def cache_keys(self) -> dict[str, str | None]:
        return {name: r.key for name, r in self.stages.items() if r.key is not None}


class Pipeline:
    """Runs the stages of ``config`` in order; each stage runs once (``result.stages`` holds what ran).

    ``dataset`` / ``preferences`` / ``score_model`` given here replace the dataset stage, the labels stage (a
    ``PreferenceDataset`` or a feedback file) and the score ensemble's fit. ``verbose`` prints one line per stage
    with its time, and epoch progress bars for the models.
    """

    def __init__(
        self,
        config: PipelineConfig,
        dataset: OfflineDataset | str | os.PathLike | None = None,
        preferences: PreferenceDataset | str | os.PathLike | None = None,
        *,
        score_model: Any = None,
        score_key: str | None = None,
        heatmap_path: str | os.PathLike | None = None,
        trust_pickle: bool = False,
        allow_mismatch: bool = False,
        verbose: int = 1,
    ):
        self.config = config
        self.trust_pickle = trust_pickle  # pickled inputs load in full (else numpy arrays and containers only)
        self.allow_mismatch = allow_mismatch  # labels made on another dataset are accepted
        self.verbose = verbose
        self.heatmap_path = heatmap_path
        self._given_dataset = dataset
        self._given_preferences = preferences
        self._given_score = (score_model, score_key)
        self._dataset_fp: str | None = None
        self.result = PipelineResult(env_name=config.env, dataset=None, config=config)  # type: ignore[arg-type]

    def run(self, until: str = "relabel") -> PipelineResult:
        """Every stage up to ``until`` (``augment`` stops before the reward model); returns the result."""
        cfg, result = self.config, self.result
        if cfg.cache:
            clean_cache(cfg.cache_root)  # what a killed run left behind
        self.dataset()
        self.labels()
        if cfg.ground_truth:
            result.rewards = result.dataset.rewards.copy() if until == "relabel" else None
            return result
        if until == "labels":
            return result
        self.augment()
        if until == "augment" or cfg.reward is None:
            return result
        self.reward()
        if until == "relabel":
            self.relabel()
        return result

    # ------------------------------------------------------------------ the stages, each run once
    def dataset(self) -> OfflineDataset:
        given = self._given_dataset
        if "dataset" not in self.result.stages:
            if isinstance(given, OfflineDataset):
                self._record(StageResult("dataset", given, info="given"), quiet=True)
            else:
                what = "loading" if given is not None else f"collecting or loading the cached {self.config.env} dataset"
                self._run("dataset", what, stages.dataset_stage, self.config, given, self.trust_pickle)
                if given is not None:  # a file: made on this env? (a collected dataset is)
                    stages.check_dataset_env(self.result.stages["dataset"].output, self.config.env, given)
            self.result.dataset = self.result.stages["dataset"].output
        return self.result.dataset

    def labels(self) -> PreferenceDataset | None:
        if "labels" not in self.result.stages:
            cfg, given = self.config, self._given_preferences
            fb = cfg.feedback
            if isinstance(given, (str, os.PathLike)):
                what = f"reading {given}"
            elif given is not None or cfg.ground_truth or cfg.uses_teacher:
                what = ""
            elif fb.query == "oprl":
                rounds = cfg.oprl_kwargs().get("n_rounds", 5)
                what = f"OPRL selects {fb.n_feedback} pairs of {fb.segment_length} steps in {rounds} rounds"
            else:
                what = f"scripted teacher labels {fb.n_feedback} pairs of {fb.segment_length} steps"
            res = self._run("labels", what, stages.labels_stage, cfg, self.dataset(), given, self.dataset_fp,
                            self.trust_pickle, self.allow_mismatch, quiet=not what)  # fmt: skip
            self.result.preferences = res.output
        return self.result.preferences

    def score(self) -> StageResult[Any] | None:
        """The score ensemble, when the method uses one (on the ranking's pairs for ``X+Y``)."""
        cfg = self.config
        if not cfg.uses_score_model:
            return None
        if "score" not in self.result.stages:
            labels = self._augment_input()
            model, key = self._given_score
            if model is not None:
                self._record(StageResult("score", model, key=key, info="given"), quiet=True)
            else:
                kw = cfg.score.model_kwargs()
                what = f"score ensemble: {kw['n_members']} x MR-{kw['kind']}, {kw.get('n_epochs', '?')} epochs"
                self._run("score", what, stages.score_stage, cfg, labels, self.dataset_fp, self.verbose)
            self.result.score_model = self.result.stages["score"].output
        return self.result.stages["score"]

    def augment(self) -> Augmentation:
        if "augment" not in self.result.stages:
            cfg = self.config
            score = self.score()
            labels = self._augment_input()
            what = f"{cfg.augmentation.method} augmentation"
            _, last = cfg.augmentation.parts()
            if cfg.uses_teacher and "ranking" not in self.result.stages:
                what += f" ({cfg.feedback.n_feedback} teacher queries)"
            res = self._run("augment", what, stages.augment_stage, cfg, labels, score, self.dataset(),
                            self.dataset_fp, self.heatmap_path)  # fmt: skip
            out = res.output
            if labels is None:  # LiRE / SeqRank alone: their ranked pairs are the labeled set
                self.result.preferences = out.refined
            else:
                self.result.preferences = labels
            self.result.augmenter, self.result.augmented, self.result.refined = (
                out.augmenter,
                out.augmented,
                out.refined,
            )
            self.result.diagnostics = {**out.diagnostics, **self._timing_keys()} if last != "none" else {}
            if "oprl" in self.result.stages["labels"].details:
                self.result.diagnostics["oprl"] = self.result.stages["labels"].details["oprl"]
        return self.result.stages["augment"].output

    def reward(self) -> Any:
        if "reward" not in self.result.stages:
            cfg = self.config
            assert cfg.reward is not None
            kw = cfg.reward_kwargs()
            what = f"{cfg.reward.model} reward model"
            if "n_members" in kw and "kind" in kw:
                what += f": {kw['n_members']} x MR-{kw['kind']}, {kw.get('n_epochs', '?')} epochs"
            refined = self.augment().refined
            self._run("reward", what, stages.reward_stage, cfg, refined, self.dataset_fp, self.verbose)
            self.result.reward_model = self.result.stages["reward"].output
        return self.result.reward_model

    def relabel(self) -> np.ndarray:
        if "relabel" not in self.result.stages:
            what = f"relabeling {len(self.dataset())} transitions"
            self._run("relabel", what, stages.relabel_stage, self.config, self.dataset(), self.reward())
            self.result.rewards = self.result.stages["relabel"].output
        return self.result.rewards  # type: ignore[return-value]

    # ------------------------------------------------------------------ helpers
    @property
    def dataset_fp(self) -> str:
        if self._dataset_fp is None:
            self._dataset_fp = fingerprint_dataset(self.dataset())
        return self._dataset_fp

    def _augment_input(self) -> PreferenceDataset | None:
        """The pairs the (last) augmenter works on: F_l, or for ``X+Y`` the ranking's pairs."""
        cfg = self.config
        first, _ = cfg.augmentation.parts()
        if first is None:
            return self.labels()
        if "ranking" not in self.result.stages:
            what = f"{first} ranking ({cfg.feedback.n_feedback} teacher queries)"
            res = self._run("ranking", what, stages.ranking_stage, cfg, self.dataset(), self.dataset_fp)
            res.info = f"{len(res.output.refined)} ranked pairs" + (f"; {res.info}" if res.info else "")
        return self.result.stages["ranking"].output.refined

    def _timing_keys(self) -> dict[str, Any]:
        """The augmentation's timing keys: ``score_cache_hit`` (None: no score ensemble from the cache),
        ``score_fit_seconds`` (the fit; on a hit the fit that wrote the entry), ``score_seconds`` (this run's time
        getting it), ``augment_cache_hit``, ``augment_seconds`` (this run's time in the augment stage) and
        ``seconds_from_scratch`` (what the augmentation costs without any cache)."""
        stages_ = self.result.stages
        score, aug = stages_.get("score"), stages_["augment"]
        own = aug.output.diagnostics.get("seconds")
        own = None if own is None or not np.isfinite(own) else float(own)
        fit = None if score is None else score.fit_seconds
        if score is None or score.hit is None:  # no score ensemble, or one given (a file)
            from_scratch = own
        else:
            from_scratch = None if fit is None or own is None else float(fit) + own
        ranking = stages_.get("ranking")
        out = {
            "score_cache_hit": None if score is None else score.hit,
            "score_fit_seconds": fit,
            "score_seconds": None if score is None else score.seconds,
            "augment_cache_hit": bool(aug.hit),
            "augment_seconds": aug.seconds,
            "seconds_from_scratch": from_scratch,
        }
        if ranking is not None:
            fit_rank = ranking.output.diagnostics.get("seconds")
            out.update(ranking_cache_hit=bool(ranking.hit), ranking_seconds=ranking.seconds, ranking_fit_seconds=fit_rank)
            if out["seconds_from_scratch"] is not None:
                out["seconds_from_scratch"] += fit_rank or 0.0
        return out

    def _run(self, name: str, what: str, fn: Any, *args: Any, quiet: bool = False) -> StageResult[Any]:
        if self.verbose and not quiet:
            print(f"[sb3-pref] {name}: {what} ...", flush=True)
        res = fn(*args)
        self._record(res, quiet)
        return res

    def _record(self, res: StageResult[Any], quiet: bool = False) -> None:
        self.result.stages[res.name] = res
        if self.verbose and not quiet:
            extra = f" ({res.info})" if res.info else ""
            print(f"[sb3-pref] {res.name}: done in {res.seconds:.1f} s{extra}", flush=True)

    def record(self, res: StageResult[Any]) -> None:
        """Add a stage run outside ``run`` (the wrapper's relabeling, a policy's training) to the result."""
        self._record(res, quiet=True)


def run_pipeline(
    env_name: str | PipelineConfig,
    dataset: OfflineDataset | str | os.PathLike | None = None,
    preferences: PreferenceDataset | str | os.PathLike | None = None,
    augment: str = "cuda",
    reward: str | None = "mr-linear",
    seed: int | None = None,
    *,
    verbose: int = 1,
    relabel_rewards: bool = True,
    **kwargs: Any,
) -> PipelineResult:
    """Every stage up to the relabeled rewards; ``make_pref_env`` wraps the result around the evaluation env.

    Takes a ``PipelineConfig``, or ``make_pref_env``'s arguments: ``seed`` (None means 0) seeds the score ensemble,
    the augmenter and the reward model; the dataset and the labeled pairs have their own seeds
    (``data_kwargs["seed"]``, ``feedback_seed``) so that every method and seed of a benchmark sees the same data
    and labels, as in the paper. ``lire`` and ``seqrank`` spend the label budget (``n_feedback`` teacher queries)
    themselves; ``lire+cuda`` runs CUDA on LiRE's pairs. ``relabel_rewards=False`` leaves the last stage to
    ``wrap_env``. ``reward=None`` stops after the augmentation (for IPL and DPPO, which take ``result.refined``).
    ``query="oprl"`` chooses the labeled pairs with OPRL's active selection (``oprl_kwargs``).
    Further keywords: ``n_feedback``, ``segment_length``, ``feedback_seed``, ``data_kwargs``, ``teacher_kwargs``,
    ``score_kwargs``, ``augment_kwargs``, ``reward_kwargs``, ``normalize``, ``cache``, ``cache_root``.
    """
    if isinstance(env_name, PipelineConfig):
        if kwargs:
            raise TypeError(f"run_pipeline(config, ...) takes no further settings, got {sorted(kwargs)}")
        config = env_name.validate()
    else:
        config = from_kwargs(env_name, augment, reward, seed, **kwargs)
        _check_given(config, preferences)
    return Pipeline(config, dataset, preferences, verbose=verbose).run("relabel" if relabel_rewards else "reward")


def _check_given(config: PipelineConfig, preferences: Any) -> None:
    """Given labels cannot go with a method that makes its own."""
    if preferences is None or config.ground_truth:
        return
    if config.uses_teacher:
        raise ValueError(
            f"augment={config.augmentation.method!r} spends the label budget on scripted-teacher queries; "
            "it takes no preferences"
        )
    if config.feedback.query == "oprl":
        raise ValueError("query='oprl' selects and labels its own pairs; it cannot use given preferences")


def make_pref_env(
    env_name: str | PipelineConfig,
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

    ``augment="none"`` is the MR-linear baseline; ``reward="gt"`` the ground-truth oracle. ``augment`` and
    ``reward`` take any registered name (``sb3_pref.augment.AUGMENTERS``, ``sb3_pref.reward.REWARD_MODELS``),
    your own included. Further keyword arguments go to ``run_pipeline`` (``n_feedback``, ``query``,
    ``score_kwargs``, ``augment_kwargs``, ``reward_kwargs``, ``cache``, ``verbose``, ...).
    """
    config = env_name if isinstance(env_name, PipelineConfig) else None
    name = config.env if config is not None else env_name
    verbose = kwargs.pop("verbose", 1)
    if config is None:  # every setting is checked before anything is built
        config = from_kwargs(name, augment, reward, seed, **kwargs)  # type: ignore[arg-type]
        _check_given(config, preferences)
    elif kwargs:
        raise TypeError(f"make_pref_env(config, ...) takes no further settings, got {sorted(kwargs)}")
    env_seed = config.seed if isinstance(env_name, PipelineConfig) else seed
    env = make_env(name, seed=env_seed, **(env_kwargs or {}))  # an unknown env fails here
    try:
        result = Pipeline(config, dataset, preferences, verbose=verbose).run("reward")
        pref_env = wrap_env(env, result, verbose=verbose)
    except BaseException:
        env.close()
        raise
    return pref_env


def wrap_env(env: Any, result: PipelineResult, verbose: int = 1) -> Any:
    """A ``LearnedRewardWrapper`` around ``env`` carrying ``result``'s dataset, reward model and stage outputs.

    Unless ``result.rewards`` is already set, the wrapper relabels the dataset here (the "relabel" stage) and
    ``result.rewards`` is its ``get_dataset()["rewards"]``.
    """
    import time

    normalize = None if result.config is None or result.config.reward is None else result.config.reward.normalize
    kwargs = {} if normalize is None else {"normalize": normalize}
    pref_env = LearnedRewardWrapper(env, result.reward_model, dataset=result.dataset, **kwargs)
    pref_env.pipeline = result
    if result.rewards is None:
        if verbose:
            print(f"[sb3-pref] relabel: relabeling {len(result.dataset)} transitions ...", flush=True)
        t0 = time.perf_counter()
        result.rewards = np.asarray(pref_env.get_dataset()["rewards"], dtype=np.float32)
        info = f"reward range [{result.rewards.min():.3g}, {result.rewards.max():.3g}]"
        res = StageResult("relabel", result.rewards, time.perf_counter() - t0, info=info)
        result.stages["relabel"] = res
        if verbose:
            print(f"[sb3-pref] relabel: done in {res.seconds:.1f} s ({info})", flush=True)
    return pref_env


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `sb3-pref train` or sb3_pref.make_pref_env")
