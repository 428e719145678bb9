"""The offline preference-based RL pipeline: a typed config, one function per stage, the stage cache.

- ``config.py``: ``PipelineConfig`` and its sections (``DataConfig``, ``FeedbackConfig``, ``ScoreConfig``,
  ``AugmentConfig``, ``RewardConfig``), checked in full before any stage runs;
- ``stages.py``: ``dataset_stage``, ``labels_stage``, ``ranking_stage``, ``score_stage``, ``augment_stage``,
  ``reward_stage``, ``relabel_stage``, each returning a ``StageResult``;
- ``cache.py``: keys and entries under ``$SB3_PREF_DATA/cache``;
- ``run.py``: ``Pipeline`` (the stages in order), ``run_pipeline``, ``make_pref_env``, ``wrap_env``.
"""

from sb3_pref.pipeline.cache import (
    CacheInfo,
    cache_dir,
    cache_key,
    code_fingerprint,
    fingerprint_dataset,
    fingerprint_preferences,
)
from sb3_pref.pipeline.config import (
    QUERY_METHODS,
    SCORE_DEFAULTS,
    AugmentConfig,
    ConfigError,
    DataConfig,
    FeedbackConfig,
    PipelineConfig,
    RewardConfig,
    ScoreConfig,
)
from sb3_pref.pipeline.run import Pipeline, PipelineResult, make_pref_env, run_pipeline, wrap_env
from sb3_pref.pipeline.stages import (
    Augmentation,
    StageResult,
    augment_preferences,
    augment_stage,
    dataset_stage,
    detect_feedback_format,
    fit_reward_model,
    fit_score_model,
    label_preferences,
    labels_stage,
    load_dataset,
    load_feedback,
    ranking_stage,
    relabel_stage,
    reward_stage,
    score_stage,
    select_oprl_preferences,
)

__all__ = [
    "QUERY_METHODS",
    "SCORE_DEFAULTS",
    "AugmentConfig",
    "Augmentation",
    "CacheInfo",
    "ConfigError",
    "DataConfig",
    "FeedbackConfig",
    "Pipeline",
    "PipelineConfig",
    "PipelineResult",
    "RewardConfig",
    "ScoreConfig",
    "StageResult",
    "augment_preferences",
    "augment_stage",
    "cache_dir",
    "cache_key",
    "code_fingerprint",
    "dataset_stage",
    "detect_feedback_format",
    "fingerprint_dataset",
    "fingerprint_preferences",
    "fit_reward_model",
    "fit_score_model",
    "label_preferences",
    "labels_stage",
    "load_dataset",
    "load_feedback",
    "make_pref_env",
    "ranking_stage",
    "relabel_stage",
    "reward_stage",
    "run_pipeline",
    "score_stage",
    "select_oprl_preferences",
    "wrap_env",
]
