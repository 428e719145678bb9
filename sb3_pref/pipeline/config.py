"""The pipeline's typed configuration: one dataclass per section, built from YAML, a dict, keyword arguments or the
command line, and checked in full before any stage runs.

Sections (the keys of ``zoo/hyperparams/*.yml``)::

    data          how the offline dataset is collected (collect_dataset arguments)
    feedback      the labeled pairs: n_feedback, segment_length, seed, teacher, query, oprl
    score         the score ensemble (RewardEnsemble arguments)
    augmentation  method, then the augmenter's arguments
    reward        model, normalize, the MR ensemble's arguments, and <model>: {...} for other models (pt: {...})
    <algo>        the policy learner (n_timesteps, policy, policy_kwargs, log_interval, then the class's arguments)
    eval          eval_freq, eval_episodes, final_eval_episodes, n_eval_envs, overlap

Every key is checked: an unknown key fails with the closest names; a value of the wrong type or out of range fails
naming ``section.key``; a key that only another method takes (``augmentation.z`` with ``method: confidence``) is
recorded in ``ignored`` (and in a run's ``config.yml``), never dropped silently.
"""

from __future__ import annotations

import copy
import difflib
import inspect
import math
from dataclasses import dataclass, field
from typing import Any

from sb3_pref.augment import AUGMENTERS, augment_methods, split_method
from sb3_pref.data.collect import SOURCE_KEYWORDS, SOURCES, collect_dataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.make import env_suite
from sb3_pref.gemm import GEMM_CHOICES
from sb3_pref.registry import unknown_message
from sb3_pref.reward import REWARD_MODELS, reward_choices, reward_defaults
from sb3_pref.reward.active import OPRLQuerySelector
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import DataError

PRECISION_KEY = "precision"
QUERY_METHODS = ("random", "oprl")
NORMALIZE = (None, "minmax")
SECTIONS = ("data", "feedback", "score", "augmentation", "reward", "eval")

# The paper's score function (Table 7): 7 x MR-exp, 200 epochs.
SCORE_DEFAULTS: dict[str, Any] = {"kind": "exp", "n_members": 7, "n_epochs": 200}

# Constructor arguments the pipeline sets itself (seeds, logging, data): never a config key.
RESERVED = frozenset({"self", "random_state", "seed", "verbose", "env", "dataset", "preferences", "_init_setup_model"})
# Keys whose value must be a positive integer / a positive number / lie in [0, 1], wherever they appear.
POSITIVE_INT = frozenset(
    {"n_members", "n_epochs", "batch_size", "predict_batch_size", "n_pairs", "n_candidates", "n_queries", "k_max",
     "n_timesteps", "n_feedback", "segment_length", "eval_episodes", "final_eval_episodes", "log_interval",
     "n_rounds", "n_episodes", "n_steps", "n_init", "n_layers", "n_heads", "embed_dim", "q_budget"}
)  # fmt: skip
# Counts and sizes stay below 2**31: a larger one overflows int64 arithmetic (2**62-step segments) or memory.
MAX_COUNT = 2**31 - 1
# Keys whose value is a list of layer widths (the score/reward MLPs, policy_kwargs' net_arch); each width at most
# MAX_WIDTH units.
LAYER_SIZES = frozenset({"hidden_sizes", "net_arch", "predictor_arch"})
MAX_WIDTH = 65536
POSITIVE = frozenset({"learning_rate", "beta", "max_exp_adv", "temperature"})
UNIT_INTERVAL = frozenset({"gamma", "tau", "expectile", "dropout", "tie_ratio", "eps_mistake", "flip_rate"})


class ConfigError(DataError):
    """A bad configuration value or key; names ``section.key``."""


# ---------------------------------------------------------------------------------------------- checks
def suggest(name: str, choices: Any) -> str:
    close = difflib.get_close_matches(str(name), sorted(map(str, choices)), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_choice(where: str, value: Any, choices: Any) -> None:
    choices = list(choices)
    if value not in choices:
        raise ConfigError(unknown_message(where, value, ["null" if c is None else str(c) for c in choices]))


def parameters(target: Any) -> dict[str, inspect.Parameter]:
    """The named constructor (or function) arguments of ``target``, without ``*args`` / ``**kwargs``."""
    params = inspect.signature(target).parameters
    return {n: p for n, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}


def _annotation_types(param: inspect.Parameter) -> set[type] | None:
    """The plain types an annotation allows (``int | None`` -> {int, NoneType}); None when it holds anything else."""
    ann = param.annotation
    if ann is inspect.Parameter.empty:
        return None
    text = ann if isinstance(ann, str) else getattr(ann, "__name__", str(ann))
    names = {"int": int, "float": float, "bool": bool, "str": str, "None": type(None)}
    out = set()
    for token in str(text).split("|"):
        token = token.strip()
        if token not in names:
            return None
        out.add(names[token])
    return out


def check_value(where: str, key: str, value: Any, param: inspect.Parameter | None = None) -> None:
    """Type (from the argument's annotation) and range (from the key's name) of one value."""
    allowed = _annotation_types(param) if param is not None else None
    if allowed is not None:
        ok = (
            (value is None and type(None) in allowed)
            or (isinstance(value, bool) and bool in allowed)
            or (not isinstance(value, bool) and isinstance(value, int) and (int in allowed or float in allowed))
            or (isinstance(value, float) and float in allowed)
            or (isinstance(value, str) and str in allowed)
        )
        if not ok:
            names = " or ".join(sorted("null" if t is type(None) else t.__name__ for t in allowed))
            raise ConfigError(f"{where}.{key} must be {names}, got {value!r}")
    if isinstance(value, bool) or value is None:
        return
    if key == "gemm":  # the fused updates' matmul library (sb3_pref/gemm.py), checked before any stage runs
        check_choice(f"{where}.{key}", value, GEMM_CHOICES)
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}.{key} must be a finite number, got {value!r}")
    if key in POSITIVE_INT and (not isinstance(value, int) or value < 1):
        raise ConfigError(f"{where}.{key} must be a positive integer, got {value!r}")
    if key in POSITIVE_INT and value > MAX_COUNT:
        raise ConfigError(f"{where}.{key} must be at most 2**31 - 1, got {value!r}")
    if key in LAYER_SIZES:
        check_layer_sizes(f"{where}.{key}", value)
    if key in POSITIVE and isinstance(value, (int, float)) and not value > 0:
        raise ConfigError(f"{where}.{key} must be positive, got {value!r}")
    if key in UNIT_INTERVAL and isinstance(value, (int, float)) and not 0 <= value <= 1:
        raise ConfigError(f"{where}.{key} must lie in [0, 1], got {value!r}")


def check_layer_sizes(where: str, value: Any) -> None:
    """A list (or tuple) of layer widths, each a positive integer of at most ``MAX_WIDTH``; an empty list is no
    hidden layer."""
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where} must be a list of layer widths such as [256, 256], got {value!r}")
    for width in value:
        if isinstance(width, bool) or not isinstance(width, int) or not 1 <= width <= MAX_WIDTH:
            raise ConfigError(
                f"{where} must hold positive integer widths of at most {MAX_WIDTH}, got {width!r} in {list(value)!r}"
            )


def check_kwargs(where: str, kwargs: dict[str, Any], target: Any, reserved: frozenset[str] = RESERVED) -> None:
    """Every key of ``kwargs`` is a (non-reserved) argument of ``target``, with a value of the right type."""
    params = {n: p for n, p in parameters(target).items() if n not in reserved}
    for key, value in kwargs.items():
        if key not in params:
            raise ConfigError(f"unknown hyperparameter {where}.{key}{suggest(key, params)}")
        check_value(where, key, value, params[key])


def _mapping(where: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a mapping, got {value!r}")
    return dict(value)


def _split(where: str, values: Any, own: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """A section's mapping -> (its own keys with defaults filled in, the rest)."""
    values = _mapping(where, values)
    return {k: values.pop(k, v) for k, v in own.items()}, values


def check_device(device: str) -> None:
    """``auto``, ``cpu``, ``cuda[:N]`` (only where CUDA is available) or ``mps``."""
    if not isinstance(device, str):
        raise ConfigError(f"--device must be a string, got {device!r}")
    if device == "auto":
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"unknown --device {device!r}; choose auto, cpu, cuda, cuda:N or mps") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available on this machine (torch {torch.__version__})")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"--device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device!r}: MPS is not available on this machine")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"unsupported --device {device!r}; choose auto, cpu, cuda, cuda:N or mps")


# ---------------------------------------------------------------------------------------------- sections
@dataclass
class DataConfig:
    """``collect_dataset`` arguments (used when no dataset is given)."""

    source: str | None = None
    n_episodes: int | None = None
    n_steps: int | None = None
    seed: int = 0
    policy: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def collect_kwargs(self) -> dict[str, Any]:
        own = {"source": self.source, "n_episodes": self.n_episodes, "n_steps": self.n_steps, "seed": self.seed,
               "policy": self.policy}  # fmt: skip
        return {k: v for k, v in {**own, **self.kwargs}.items() if v is not None}

    def validate(self, env: str | None = None) -> None:
        reserved = (RESERVED - {"seed"}) | {"env_name", "out", "force", "progress"}
        params = parameters(collect_dataset)
        for key, value in {**self.collect_kwargs(), **self.kwargs}.items():
            if key in reserved:
                raise ConfigError(f"data.{key} is set by the pipeline, not by the config")
            check_value("data", key, value, params.get(key))
        if self.source is not None and self.source not in SOURCES:
            check_choice("data.source", self.source, SOURCES)
        source = self.source
        if source is None and env is not None:
            try:
                source = "scripted" if env_suite(env) == "metaworld" else "sac"
            except Exception:  # an unknown env fails with its own message elsewhere
                source = None
        extra = [k for k in self.kwargs if k not in params]
        if source is not None and extra:
            allowed = SOURCE_KEYWORDS.get(source, ())
            for key in extra:
                if key not in allowed:
                    taken = ", ".join(allowed) or "nothing else"
                    raise ConfigError(f"unknown hyperparameter data.{key} for source {source!r} (it takes {taken})"
                                      f"{suggest(key, allowed)}")  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "n_episodes": self.n_episodes, "n_steps": self.n_steps, "seed": self.seed,
                "policy": self.policy, **self.kwargs}  # fmt: skip


@dataclass
class FeedbackConfig:
    """The labeled pairs F_l: the scripted teacher's ``n_feedback`` random pairs, or OPRL's active choice."""

    n_feedback: int = 500
    segment_length: int = 25
    seed: int = 0
    teacher: dict[str, Any] = field(default_factory=dict)
    query: str = "random"
    oprl: dict[str, Any] = field(default_factory=dict)

    def teacher_kwargs(self) -> dict[str, Any]:
        return {"segment_length": self.segment_length, **self.teacher}

    def validate(self) -> None:
        for key in ("n_feedback", "segment_length", "seed"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"feedback.{key} must be an integer, got {value!r}")
            check_value("feedback", key, value)
        check_choice("feedback.query", self.query, QUERY_METHODS)
        check_kwargs("feedback.teacher", self.teacher, ScriptedTeacher, RESERVED - {"random_state"})
        try:
            ScriptedTeacher(**self.teacher_kwargs())._check_params()
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"feedback.teacher: {exc}") from exc
        if self.oprl:
            check_kwargs("feedback.oprl", self.oprl, OPRLQuerySelector, RESERVED | {"n_feedback", "segment_length"})
            ensemble = _mapping("feedback.oprl.ensemble_kwargs", self.oprl.get("ensemble_kwargs"))
            check_kwargs("feedback.oprl.ensemble_kwargs", ensemble, RewardEnsemble, RESERVED - {"random_state"})

    def to_dict(self) -> dict[str, Any]:
        return {"n_feedback": self.n_feedback, "segment_length": self.segment_length, "seed": self.seed,
                "teacher": dict(self.teacher), "query": self.query, "oprl": dict(self.oprl)}  # fmt: skip


@dataclass
class ScoreConfig:
    """The score ensemble's ``RewardEnsemble`` arguments (defaults: ``SCORE_DEFAULTS``)."""

    kwargs: dict[str, Any] = field(default_factory=dict)

    def model_kwargs(self) -> dict[str, Any]:
        return {**SCORE_DEFAULTS, **self.kwargs}

    def validate(self) -> None:
        check_kwargs("score", self.kwargs, RewardEnsemble)
        _check_params("score", RewardEnsemble, self.model_kwargs())

    def to_dict(self) -> dict[str, Any]:
        return _with_defaults(RewardEnsemble, self.model_kwargs())


@dataclass
class AugmentConfig:
    """The augmentation method (``augment_methods()``: a registered augmenter or ``X+Y``) and its arguments."""

    method: str = "cuda"
    kwargs: dict[str, Any] = field(default_factory=dict)

    def parts(self) -> tuple[str | None, str]:
        return split_method(self.method)

    def classes(self) -> list[type]:
        return [AUGMENTERS[name] for name in self.parts() if name is not None]

    def augmenter_kwargs(self, name: str, segment_length: int, n_feedback: int) -> dict[str, Any]:
        """The arguments of augmenter ``name`` (one part of the method): the keys its class takes, plus the
        feedback section's segment length and, for a method that queries the teacher, its label budget."""
        cls = AUGMENTERS[name]
        params = parameters(cls)
        out = {k: v for k, v in self.kwargs.items() if k in params}
        if "segment_length" in params:
            out.setdefault("segment_length", segment_length)
        if getattr(cls, "uses_teacher", False) and "n_queries" in params:
            out.setdefault("n_queries", n_feedback)
        return out

    def ignored(self) -> dict[str, str]:
        """Keys another augmenter takes but the chosen method does not."""
        taken = set().union(*(parameters(c) for c in self.classes()))
        return {f"augmentation.{k}": f"not an argument of {self.method}" for k in self.kwargs if k not in taken}

    def validate(self, segment_length: int = 25, n_feedback: int = 500) -> None:
        if self.method not in augment_methods():
            teacher = [n for n, c in AUGMENTERS.items() if c.uses_teacher]
            message = unknown_message("augmentation.method", self.method, augment_methods())
            head = message.split("; choose one of")[0]
            raise ConfigError(f"{head}; choose one of {', '.join(AUGMENTERS)}, or X+Y with X in {', '.join(teacher)}")
        every: dict[str, inspect.Parameter] = {}
        for cls in AUGMENTERS.values():
            every.update({n: p for n, p in parameters(cls).items() if n not in RESERVED})
        for key, value in self.kwargs.items():
            if key not in every:
                raise ConfigError(f"unknown hyperparameter augmentation.{key}{suggest(key, every)}")
            check_value("augmentation", key, value, every[key])
        for name in self.parts():
            if name is None:
                continue
            kwargs = self.augmenter_kwargs(name, segment_length, n_feedback)
            try:
                AUGMENTERS[name](**kwargs)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"augmentation ({name}): {exc}") from exc

    def to_dict(self, segment_length: int = 25, n_feedback: int = 500) -> dict[str, Any]:
        out: dict[str, Any] = {"method": self.method}
        for name, cls in zip([n for n in self.parts() if n is not None], self.classes(), strict=False):
            kwargs = _with_defaults(cls, self.augmenter_kwargs(name, segment_length, n_feedback))
            out.update({k: v for k, v in kwargs.items() if k not in ("segment_length", "n_queries")})
        out.update({k: v for k, v in self.kwargs.items() if k not in out})  # the ignored keys stay visible
        return out


@dataclass
class RewardConfig:
    """The reward model trained from scratch on F_refined (``reward_choices()``; ``gt`` = ground truth).

    The MR models (``mr-linear``, ``mr-exp``) take the section's flat keys; any other model takes the nested
    mapping named after it (``pt: {...}``) plus ``precision``.
    """

    model: str = "mr-linear"
    normalize: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)
    nested: dict[str, dict[str, Any]] = field(default_factory=dict)

    def model_class(self) -> type:
        return REWARD_MODELS[self.model]

    def _flat(self) -> bool:
        return "kind" in reward_defaults(self.model)  # the MR family

    def model_kwargs(self) -> dict[str, Any]:
        kwargs = reward_defaults(self.model)
        if self._flat():
            kwargs.update(self.kwargs)
        else:
            if PRECISION_KEY in self.kwargs and PRECISION_KEY in parameters(self.model_class()):
                kwargs[PRECISION_KEY] = self.kwargs[PRECISION_KEY]
            kwargs.update(self.nested.get(self.model) or {})
        return kwargs

    def ignored(self) -> dict[str, str]:
        if self.model == "gt":
            return {}
        out = {}
        if not self._flat():
            out.update({f"reward.{k}": f"not used by {self.model}" for k in self.kwargs if k != PRECISION_KEY})
        out.update({f"reward.{k}": f"not used by {self.model}" for k, v in self.nested.items() if k != self.model and v})
        return out

    def validate(self) -> None:
        check_choice("reward.model", self.model, reward_choices())
        check_choice("reward.normalize", self.normalize, NORMALIZE)
        check_kwargs("reward", self.kwargs, RewardEnsemble, RESERVED | {"kind"})
        for name, values in self.nested.items():
            if name not in REWARD_MODELS:
                raise ConfigError(f"unknown hyperparameter reward.{name}{suggest(name, list(REWARD_MODELS))}")
            check_kwargs(f"reward.{name}", _mapping(f"reward.{name}", values), REWARD_MODELS[name])
        if self.model != "gt":
            _check_params("reward", self.model_class(), self.model_kwargs())

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"model": self.model, "normalize": self.normalize}
        if self.model != "gt" and self._flat():
            out.update({k: v for k, v in _with_defaults(REWARD_MODELS[self.model], self.model_kwargs()).items()
                        if k != "kind"})  # fmt: skip
        else:
            out.update(self.kwargs)
        nested = {k: dict(v or {}) for k, v in self.nested.items()}
        if self.model != "gt" and not self._flat():
            nested[self.model] = _with_defaults(self.model_class(), self.model_kwargs())
        out.update(nested)
        return out


def _with_defaults(cls: type, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with every other (non-reserved) argument of ``cls`` at its default: the complete resolved set."""
    out = {n: p.default for n, p in parameters(cls).items()
           if n not in RESERVED and n != "device" and p.default is not inspect.Parameter.empty}  # fmt: skip
    out.update({k: v for k, v in kwargs.items() if k not in RESERVED and k != "device"})
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def _check_params(where: str, cls: type, kwargs: dict[str, Any]) -> None:
    """The class's own checks (``_check_params``), which need no data."""
    try:
        model = cls(**{k: v for k, v in kwargs.items() if k in parameters(cls)})
        check = getattr(model, "_check_params", None)
        if check is not None:
            check()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


# ---------------------------------------------------------------------------------------------- the pipeline
@dataclass
class PipelineConfig:
    """Everything the stages up to the relabeled rewards depend on. ``reward.model = None``: stop after the
    augmentation (reward-free learners such as IPL and DPPO take F_refined directly)."""

    env: str
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    augmentation: AugmentConfig = field(default_factory=AugmentConfig)
    reward: RewardConfig | None = field(default_factory=RewardConfig)
    device: str = "auto"
    cache: bool = True
    cache_root: str | None = None

    # ------------------------------------------------------------------ what runs
    @property
    def ground_truth(self) -> bool:
        return self.reward is not None and self.reward.model == "gt"

    @property
    def uses_teacher(self) -> bool:
        """The first augmenter spends the label budget on teacher queries (LiRE, SeqRank): no labels stage."""
        first = self.augmentation.classes()[0]
        return bool(getattr(first, "uses_teacher", False))

    @property
    def uses_score_model(self) -> bool:
        return any(getattr(c, "uses_score_model", False) for c in self.augmentation.classes())

    def score_kwargs(self) -> dict[str, Any]:
        kwargs = self.score.model_kwargs()
        kwargs.setdefault("random_state", self.seed)
        return self._with_device(kwargs, "score")

    def reward_kwargs(self) -> dict[str, Any]:
        assert self.reward is not None and not self.ground_truth
        kwargs = self.reward.model_kwargs()
        kwargs.setdefault("random_state", self.seed)
        return self._with_device(kwargs, "reward")

    def augmenter_kwargs(self, name: str) -> dict[str, Any]:
        kwargs = self.augmentation.augmenter_kwargs(name, self.feedback.segment_length, self.feedback.n_feedback)
        kwargs.setdefault("random_state", self.seed)
        return kwargs

    def oprl_kwargs(self) -> dict[str, Any]:
        """``OPRLQuerySelector`` arguments; its disagreement ensemble defaults to the score ensemble's settings."""
        out = dict(self.feedback.oprl)
        if out.get("ensemble_kwargs") is None:
            out["ensemble_kwargs"] = self.score.model_kwargs()
        else:
            out["ensemble_kwargs"] = dict(out["ensemble_kwargs"])
        return out

    def _with_device(self, kwargs: dict[str, Any], section: str) -> dict[str, Any]:
        if self.device != "auto" and "device" not in kwargs:
            cls = self.reward.model_class() if section == "reward" and self.reward else None
            if cls is None or "device" in parameters(cls):
                kwargs["device"] = self.device
        return kwargs

    @property
    def ignored(self) -> dict[str, str]:
        """Keys the chosen methods do not use (stated in a run's ``config.yml``)."""
        out: dict[str, str] = {}
        if not self.ground_truth:
            out.update(self.augmentation.ignored())
        if self.reward is not None:
            out.update(self.reward.ignored())
        return out

    # ------------------------------------------------------------------ checks
    def validate(self) -> PipelineConfig:
        """Every check that needs no data; raises ``ConfigError`` naming the key."""
        if not isinstance(self.env, str) or not self.env:
            raise ConfigError(f"env must be a non-empty name, got {self.env!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"seed must be an integer, got {self.seed!r}")
        check_device(self.device)
        self.data.validate(self.env)
        self.feedback.validate()
        self.score.validate()
        self.augmentation.validate(self.feedback.segment_length, self.feedback.n_feedback)
        if self.reward is not None:
            self.reward.validate()
        if self.feedback.query == "oprl" and not self.ground_truth:
            if self.uses_teacher:
                raise ConfigError(
                    f"feedback.query oprl cannot be combined with augmentation.method {self.augmentation.method}, "
                    "which spends the label budget itself"
                )
            kwargs = {k: v for k, v in self.oprl_kwargs().items()}
            try:
                OPRLQuerySelector(
                    n_feedback=self.feedback.n_feedback, segment_length=self.feedback.segment_length, **kwargs
                )._check_params()
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"feedback.oprl: {exc}") from exc
        return self

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dict(cls, env: str, sections: dict[str, Any], seed: int = 0, **top: Any) -> PipelineConfig:
        """From the YAML sections (``data``, ``feedback``, ``score``, ``augmentation``, ``reward``); ``reward: null``
        or a missing reward section with ``top["reward"] = None`` stops after the augmentation."""
        unknown = [k for k in sections if k not in SECTIONS]
        if unknown:
            raise ConfigError(f"unknown hyperparameter section {unknown[0]!r}{suggest(unknown[0], SECTIONS)}")
        data_own, data_rest = _split("data", sections.get("data"), {"source": None, "n_episodes": None,
                                                                    "n_steps": None, "seed": 0, "policy": None})  # fmt: skip
        fb_own, fb_rest = _split("feedback", sections.get("feedback"), FeedbackConfig().to_dict())
        if fb_rest:
            key = next(iter(fb_rest))
            raise ConfigError(f"unknown hyperparameter feedback.{key}{suggest(key, fb_own)}")
        fb_own["teacher"] = _mapping("feedback.teacher", fb_own["teacher"])
        fb_own["oprl"] = _mapping("feedback.oprl", fb_own["oprl"])
        aug_own, aug_rest = _split("augmentation", sections.get("augmentation"), {"method": "cuda"})
        reward: RewardConfig | None = None
        if top.pop("reward", True) is not None:
            rew_own, rew_rest = _split("reward", sections.get("reward"), {"model": "mr-linear", "normalize": None})
            nested = {k: _mapping(f"reward.{k}", rew_rest.pop(k)) for k in list(rew_rest)
                      if k in REWARD_MODELS or isinstance(rew_rest[k], dict)}  # fmt: skip
            reward = RewardConfig(kwargs=rew_rest, nested=nested, **rew_own)
        config = cls(
            env=env, seed=seed, data=DataConfig(kwargs=data_rest, **data_own), feedback=FeedbackConfig(**fb_own),
            score=ScoreConfig(kwargs=_mapping("score", sections.get("score"))),
            augmentation=AugmentConfig(kwargs=aug_rest, **aug_own), reward=reward, **top,
        )  # fmt: skip
        return config

    def to_dict(self) -> dict[str, Any]:
        """The complete resolved sections (every argument of the chosen parts, defaults filled in)."""
        out = {
            "data": self.data.to_dict(),
            "feedback": self.feedback.to_dict(),
            "score": self.score.to_dict(),
            "augmentation": self.augmentation.to_dict(self.feedback.segment_length, self.feedback.n_feedback),
        }
        if self.reward is not None:
            out["reward"] = self.reward.to_dict()
        return copy.deepcopy(out)


def from_kwargs(
    env_name: str,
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
    cache_root: Any = None,
    query: str = "random",
    oprl_kwargs: dict[str, Any] | None = None,
) -> PipelineConfig:
    """``make_pref_env``'s keyword arguments as a validated ``PipelineConfig``."""
    teacher = dict(teacher_kwargs or {})
    teacher.pop("segment_length", None) if teacher.get("segment_length") == segment_length else None
    if query != "oprl" and oprl_kwargs:
        raise ConfigError("oprl_kwargs apply only with query='oprl'")
    data_kwargs = dict(data_kwargs or {})
    data_own = {k: data_kwargs.pop(k) for k in ("source", "n_episodes", "n_steps", "seed", "policy") if k in data_kwargs}
    rew = None
    if reward is not None:
        rkw = dict(reward_kwargs or {})
        flat = reward == "gt" or "kind" in (reward_defaults(reward) if reward in _reward_names() else {"kind": 1})
        rew = RewardConfig(model=reward, normalize=normalize, kwargs=rkw if flat else {},
                           nested={} if flat else {reward: rkw})  # fmt: skip
    config = PipelineConfig(
        env=env_name, seed=0 if seed is None else seed,
        data=DataConfig(kwargs=data_kwargs, **{"seed": 0, **data_own}),
        feedback=FeedbackConfig(n_feedback=n_feedback, segment_length=segment_length, seed=feedback_seed,
                                teacher=teacher, query=query, oprl=dict(oprl_kwargs or {})),
        score=ScoreConfig(kwargs=dict(score_kwargs or {})),
        augmentation=AugmentConfig(method=augment, kwargs=dict(augment_kwargs or {})),
        reward=rew, cache=cache, cache_root=None if cache_root is None else str(cache_root),
    )  # fmt: skip
    return config.validate()


def _reward_names() -> list[str]:
    return list(REWARD_MODELS)
