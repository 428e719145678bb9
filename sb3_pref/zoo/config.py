"""The zoo's config sections: the policy learner (``AlgoConfig``), the evaluation (``EvalConfig``) and a whole run
(``RunConfig``: the pipeline's sections plus these two), and rl-zoo's ``policy_kwargs`` strings, parsed, never
evaluated (``parse_policy_kwargs``). The pipeline's own sections are in ``sb3_pref.pipeline.config``.
"""

from __future__ import annotations

import ast
import copy
import inspect
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from sb3_pref.algos import ALGOS
from sb3_pref.pipeline.config import (
    RESERVED,
    ConfigError,
    PipelineConfig,
    _split,
    check_choice,
    _with_defaults,
    check_kwargs,
    check_layer_sizes,
    check_value,
    parameters,
    suggest,
)
from sb3_pref.zoo.run_folder import MAX_EVAL_EPISODES, MAX_FINAL_EPISODES, SEED_SCHEMES


@dataclass
class AlgoConfig:
    """The policy learner: ``name`` (``sb3_pref.algos.ALGOS``), rl-zoo's ``n_timesteps`` / ``policy`` /
    ``policy_kwargs``, the progress.csv interval, and the class's own arguments."""

    name: str = "iql"
    n_timesteps: int = 300_000
    policy: str = "MlpPolicy"
    policy_kwargs: Any = None
    log_interval: int = 1000
    kwargs: dict[str, Any] = field(default_factory=dict)

    OWN = ("n_timesteps", "policy", "policy_kwargs", "log_interval")
    # Set by the zoo from other keys or flags (n_timesteps, --device, --seed, the pipeline's pairs).
    SET_BY_ZOO = frozenset({"n_steps", "device", "policy_kwargs"})

    def algo_class(self) -> type:
        return ALGOS[self.name]

    @property
    def learns_from_preferences(self) -> bool:
        return bool(getattr(self.algo_class(), "learns_from_preferences", False))

    def validate(self) -> None:
        if self.name not in ALGOS:
            raise ConfigError(ALGOS.unknown_message(self.name))
        check_value(self.name, "n_timesteps", self.n_timesteps, _INT)
        check_value(self.name, "log_interval", self.log_interval, _INT)
        if not isinstance(self.policy, str):
            raise ConfigError(f"{self.name}.policy must be a policy name such as MlpPolicy, got {self.policy!r}")
        kwargs = dict(self.kwargs)
        lr = kwargs.pop("learning_rate", None)
        if lr is not None:
            parse_learning_rate(f"{self.name}.learning_rate", lr)
        check_kwargs(self.name, kwargs, self.algo_class(), RESERVED | self.SET_BY_ZOO)
        self.resolved_policy_kwargs()

    def resolved_policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` parsed (``parse_policy_kwargs``) and checked against the policy class's arguments, with
        ``nn.<activation>`` / ``torch.optim.<optimizer>`` names resolved to their classes."""
        where = f"{self.name}.policy_kwargs"
        kwargs = parse_policy_kwargs(self.policy_kwargs, where)
        policy_cls = getattr(self.algo_class(), "policy_aliases", {}).get(self.policy)
        return check_policy_kwargs(kwargs, policy_cls, where)

    def algo_kwargs(self) -> dict[str, Any]:
        kwargs = dict(self.kwargs)
        if "learning_rate" in kwargs:
            kwargs["learning_rate"] = parse_learning_rate(f"{self.name}.learning_rate", kwargs["learning_rate"])
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        out = {"n_timesteps": self.n_timesteps, "policy": self.policy, "policy_kwargs": self.policy_kwargs,
               "log_interval": self.log_interval}  # fmt: skip
        full = _with_defaults(self.algo_class(), self.kwargs)
        out.update({k: v for k, v in full.items() if k not in self.SET_BY_ZOO and _plain(v)})
        return out


def _plain(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str, list, dict))


_INT = inspect.Parameter("x", inspect.Parameter.KEYWORD_ONLY, annotation="int")


class LinearSchedule:
    """rl-zoo's ``lin_<value>``: the learning rate falls linearly from ``value`` to 0 over training (SB3 passes the
    remaining progress, 1 -> 0)."""

    def __init__(self, start: float):
        self.start = float(start)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.start

    def __repr__(self) -> str:
        return f"lin_{self.start:g}"


def parse_learning_rate(where: str, value: Any) -> float | LinearSchedule:
    """A positive number, or ``lin_<positive number>`` (a linear schedule)."""
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            start = float(value[4:])
        except ValueError:
            start = float("nan")
        if not math.isfinite(start) or start <= 0:
            raise ConfigError(f"{where} {value!r}: lin_<value> needs a positive number, e.g. lin_3e-4")
        return LinearSchedule(start)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where} must be a positive number or lin_<value>, got {value!r}")
    return float(value)


@dataclass
class EvalConfig:
    """Evaluation during training (every ``eval_freq`` gradient steps; -1: none) and after it. ``overlap``: the
    in-training evaluations run in the evaluation workers beside the gradient steps (``BatchedEvalCallback``); no
    effect with one process (``n_eval_envs: 1``). ``"auto"``: only where the machine has a core for every torch
    thread and every worker (``overlap_for``): on 2 cores the workers beside 2 training threads made the paper's
    setting slower, not faster (docs/zoo.md#overlapped-evaluation)."""

    eval_freq: int = 5000
    eval_episodes: int = 10
    final_eval_episodes: int | None = None
    n_eval_envs: int | str = "auto"
    overlap: bool | str = "auto"
    seed_scheme: str = "shifted"  # run_folder.SEED_SCHEMES: which start states each run seed evaluates on

    def validate(self) -> None:
        if isinstance(self.eval_freq, bool) or not isinstance(self.eval_freq, int) or self.eval_freq < -1:
            raise ConfigError(
                f"eval.eval_freq must be a positive integer (-1 or 0: none), got {self.eval_freq!r}"
            )
        check_value("eval", "eval_episodes", self.eval_episodes, _INT)
        if self.final_eval_episodes is not None:
            check_value("eval", "final_eval_episodes", self.final_eval_episodes, _INT)
        value = self.n_eval_envs
        if value is not None and value != "auto" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigError(f"eval.n_eval_envs must be a positive integer or 'auto', got {value!r}")
        if not isinstance(self.overlap, bool) and self.overlap != "auto":
            raise ConfigError(f"eval.overlap must be true, false or 'auto', got {self.overlap!r}")
        check_choice("eval.seed_scheme", self.seed_scheme, SEED_SCHEMES)
        if self.seed_scheme == "disjoint":
            for key, most in (("eval_episodes", MAX_EVAL_EPISODES), ("final_eval_episodes", MAX_FINAL_EPISODES)):
                value = getattr(self, key)
                if value is not None and value > most:
                    raise ConfigError(f"eval.{key} must be at most {most} with eval.seed_scheme disjoint (its "
                                      f"episodes would reach the next block of start states), got {value}")  # fmt: skip

    def overlap_for(self, torch_threads: int, workers: int, cores: int) -> bool:
        """``overlap`` resolved: ``"auto"`` overlaps when ``cores`` hold the training's threads and the workers."""
        if self.overlap == "auto":
            return workers > 1 and cores >= torch_threads + workers
        return bool(self.overlap)

    @property
    def n_final(self) -> int:
        return int(self.final_eval_episodes or self.eval_episodes)

    def to_dict(self) -> dict[str, Any]:
        return {"eval_freq": self.eval_freq, "eval_episodes": self.eval_episodes,
                "final_eval_episodes": self.final_eval_episodes, "n_eval_envs": self.n_eval_envs,
                "overlap": self.overlap, "seed_scheme": self.seed_scheme}  # fmt: skip


# Top-level keys of a run's config.yml besides the sections; -conf accepts them back.
RUN_KEYS = ("algo", "env", "seed", "device", "dataset", "feedback_file", "feedback_format", "hyperparams_origin", "ignored",
            "env_kwargs", "eval_env_kwargs", "trained_agent")


@dataclass
class RunConfig:
    """A ``sb3-pref train`` run: the pipeline, the policy learner and the evaluation."""

    pipeline: PipelineConfig
    algo: AlgoConfig
    eval: EvalConfig
    dataset: str | None = None
    feedback_file: str | None = None
    notes: dict[str, str] = field(default_factory=dict)  # keys set aside by the zoo (e.g. for the ground truth)

    @classmethod
    def from_dict(cls, algo: str, env: str, sections: dict[str, Any], seed: int = 0, device: str = "auto",
                  dataset: str | None = None, feedback_file: str | None = None, cache: bool = True) -> RunConfig:  # fmt: skip
        if algo not in ALGOS:
            raise ConfigError(ALGOS.unknown_message(algo))
        sections = copy.deepcopy(sections)
        algo_cfg = AlgoConfig(name=algo)
        own, rest = _split(algo, sections.pop(algo, None), {k: getattr(algo_cfg, k) for k in AlgoConfig.OWN})
        algo_cfg = AlgoConfig(name=algo, kwargs=rest, **own)
        eval_own, eval_rest = _split("eval", sections.pop("eval", None), EvalConfig().to_dict())
        if eval_rest:
            key = next(iter(eval_rest))
            raise ConfigError(f"unknown hyperparameter eval.{key}{suggest(key, EvalConfig().to_dict())}")
        notes = {}
        reward_free = bool(getattr(ALGOS[algo], "learns_from_preferences", False))
        if reward_free and sections.get("reward"):
            notes["reward"] = f"{algo} learns from the preferences directly; no reward model is trained"
        others = [s for s in sections if s in ALGOS]
        for other in others:
            notes[other] = f"settings of --algo {other}, not {algo}"
            sections.pop(other)
        if not reward_free and (sections.get("reward") or {}).get("model") == "gt":
            # The oracle trains no model and uses no labels: nothing to augment or to select.
            sections.setdefault("augmentation", {})
            sections.setdefault("feedback", {})
            if sections["augmentation"].get("method", "cuda") != "none":
                notes["augmentation.method"] = "the ground-truth reward needs no augmentation"
            if sections["feedback"].get("query", "random") != "random":
                notes["feedback.query"] = "the ground-truth reward uses no labels"
            sections["augmentation"]["method"] = "none"
            sections["feedback"]["query"] = "random"
        pipeline = PipelineConfig.from_dict(
            env, {k: v for k, v in sections.items() if not (reward_free and k == "reward")}, seed=seed, device=device,
            cache=cache, **({"reward": None} if reward_free else {}),
        )  # fmt: skip
        return cls(pipeline, algo_cfg, EvalConfig(**eval_own), dataset, feedback_file, notes)

    def validate(self) -> RunConfig:
        self.pipeline.validate()
        self.algo.validate()
        self.eval.validate()
        if self.eval.seed_scheme == "disjoint" and self.pipeline.seed < 0:
            raise ConfigError(f"eval.seed_scheme disjoint needs a seed >= 0, got {self.pipeline.seed}")
        return self

    @property
    def ignored(self) -> dict[str, str]:
        return {**self.notes, **self.pipeline.ignored}

    def to_dict(self) -> dict[str, Any]:
        """The complete resolved config, as ``config.yml`` (``-conf`` takes it back)."""
        p = self.pipeline
        out: dict[str, Any] = {"algo": self.algo.name, "env": p.env, "seed": p.seed, "device": p.device,
                               "dataset": self.dataset, "feedback_file": self.feedback_file}  # fmt: skip
        out.update(p.to_dict())
        out[self.algo.name] = self.algo.to_dict()
        out["eval"] = self.eval.to_dict()
        out["ignored"] = self.ignored
        return out


# ---------------------------------------------------------------------------------------------- policy_kwargs
_ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid", "Softplus", "Mish", "SELU", "Identity")
_OPTIMIZERS = ("Adam", "AdamW", "SGD", "RMSprop")
# The names a policy_kwargs string may use, as rl-zoo writes them (nn.ReLU, th.nn.Tanh, torch.optim.Adam, ...).
POLICY_NAMES = tuple(
    [f"{p}.{n}" for p in ("nn", "th.nn", "torch.nn") for n in _ACTIVATIONS]
    + [f"{p}.{n}" for p in ("optim", "th.optim", "torch.optim") for n in _OPTIMIZERS]
)


_POLICY_OWN = frozenset({"self", "observation_space", "action_space", "lr_schedule"})
_NET_ARCH_KEYS = ("pi", "qf", "vf")


def check_policy_kwargs(kwargs: dict[str, Any], policy_cls: type | None, where: str = "policy_kwargs") -> dict[str, Any]:
    """``kwargs`` with every key an argument of ``policy_cls`` (when known), layer widths checked
    (``check_layer_sizes``; ``net_arch`` may also be a dict of ``pi``/``qf``/``vf`` lists), ``activation_fn`` /
    ``optimizer_class`` a torch class or one of ``POLICY_NAMES`` (resolved), ``optimizer_kwargs`` a mapping, and the
    other values checked as config values are."""
    params = {} if policy_cls is None else {n: p for n, p in parameters(policy_cls).items() if n not in _POLICY_OWN}
    if policy_cls is not None and any(p.kind is p.VAR_KEYWORD for p in inspect.signature(policy_cls).parameters.values()):
        params = {}  # a policy taking **kwargs: any key may be its own
    out = dict(kwargs)
    for key, value in kwargs.items():
        if not isinstance(key, str):
            raise ConfigError(f"{where}: keys must be names, got {key!r}")
        if params and key not in params:
            raise ConfigError(f"unknown {where} key {key!r} (the policy takes {', '.join(params)}){suggest(key, params)}")
        if key == "net_arch" and isinstance(value, dict):
            if "dict" not in str(getattr(params.get(key), "annotation", "dict")):
                raise ConfigError(f"{where}.net_arch must be a list of layer widths such as [256, 256], got {value!r}")
            if sorted(map(str, value)) != sorted(_NET_ARCH_KEYS):
                raise ConfigError(f"{where}.net_arch as a dict needs the keys pi, qf and vf, got {sorted(map(str, value))}")
            for part in _NET_ARCH_KEYS:
                check_layer_sizes(f"{where}.net_arch.{part}", value[part])
        elif key in ("activation_fn", "optimizer_class"):
            base = torch.nn.Module if key == "activation_fn" else torch.optim.Optimizer
            out[key] = _policy_class(f"{where}.{key}", value, base)
        elif key == "optimizer_kwargs":
            if value is not None and not isinstance(value, dict):
                raise ConfigError(f"{where}.optimizer_kwargs must be a mapping, got {value!r}")
        else:
            check_value(where, key, value, params.get(key))
    return out


def _policy_class(where: str, value: Any, base: type) -> type:
    """A torch class for ``activation_fn`` / ``optimizer_class``: the class itself, or its name as rl-zoo writes it."""
    optim = base is torch.optim.Optimizer
    names = [f"torch.optim.{n}" for n in _OPTIMIZERS] if optim else [f"nn.{n}" for n in _ACTIVATIONS]
    if isinstance(value, type) and issubclass(value, base):
        return value
    if isinstance(value, str) and value in POLICY_NAMES and value.rpartition(".")[0].endswith("optim") == optim:
        return getattr(torch.optim if optim else torch.nn, value.rpartition(".")[2])
    close = [n for n in names if n.rpartition(".")[2].lower() == str(value).rpartition(".")[2].lower()]
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ConfigError(f"{where} must be one of {', '.join(names)}, got {value!r}{hint}")


def parse_policy_kwargs(value: Any, where: str = "policy_kwargs") -> dict[str, Any]:
    """rl-zoo's ``policy_kwargs``: a mapping, or a string such as ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``.

    The string is parsed, never evaluated: literals (numbers, strings, True/False/None, lists, tuples, dicts),
    ``dict(key=...)`` and the names in ``POLICY_NAMES``. Anything else fails naming the token.
    """
    if value is None:
        return {}
    if isinstance(value, dict):
        return dict(value)
    if not isinstance(value, str):
        raise ConfigError(f"{where} must be a mapping or a dict(...) string, got {value!r}")
    try:
        tree = ast.parse(value.strip(), mode="eval")
    except SyntaxError as exc:
        raise ConfigError(f"{where} {value!r} cannot be parsed ({exc.msg})") from exc

    def name_of(node: ast.AST) -> str | None:
        if isinstance(node, ast.Name):
            return node.id
        if isinstance(node, ast.Attribute):
            base = name_of(node.value)
            return None if base is None else f"{base}.{node.attr}"
        return None

    def resolve(dotted: str) -> Any:
        kind, _, attr = dotted.rpartition(".")
        return getattr(torch.optim if kind.endswith("optim") else torch.nn, attr)

    def build(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str, bool, type(None))):
            return node.value
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            inner = build(node.operand)
            if isinstance(inner, (int, float)) and not isinstance(inner, bool):
                return -inner if isinstance(node.op, ast.USub) else inner
        if isinstance(node, ast.List):
            return [build(e) for e in node.elts]
        if isinstance(node, ast.Tuple):
            return tuple(build(e) for e in node.elts)
        if isinstance(node, ast.Dict) and all(k is not None for k in node.keys):
            return {build(k): build(v) for k, v in zip(node.keys, node.values, strict=True)}
        if isinstance(node, ast.Call) and name_of(node.func) == "dict" and not node.args:
            if any(k.arg is None for k in node.keywords):
                raise ConfigError(f"{where}: '**' is not allowed in {value!r}")
            return {k.arg: build(k.value) for k in node.keywords}
        dotted = name_of(node)
        if dotted is not None and dotted in POLICY_NAMES:
            return resolve(dotted)
        culprit = node.func if isinstance(node, ast.Call) else node
        token = ast.get_source_segment(value.strip(), culprit) or type(culprit).__name__
        raise ConfigError(
            f"{where}: {token!r} is not allowed in {value!r}; use literals, dict(...), nn.<activation> and "
            "torch.optim.<optimizer> (the names in sb3_pref.zoo.config.POLICY_NAMES)"
        )

    result = build(tree.body)
    if not isinstance(result, dict):
        raise ConfigError(f"{where} must describe a dict, got {type(result).__name__}")
    return result
