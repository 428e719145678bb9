"""``sb3-pref train`` / ``python zoo/train.py``: the whole pipeline and a policy, rl-baselines3-zoo style.

A run goes to ``<log-folder>/<algo>/<env>_<id>/`` (a new id every time; a folder is never overwritten) and holds the
model zip, ``config.yml`` (the resolved hyperparameters), ``command.txt``, ``evaluations.npz`` (EvalCallback's format),
``progress.csv`` (SB3 csv logger), the reward model, the labeled and augmented pairs, ``diagnostics.json`` and
``summary.json``. Every check of the input (algo, env, hyperparameter keys, dataset and feedback file) runs before
the first long stage.
"""

from __future__ import annotations

import argparse
import copy
import difflib
import inspect
import json
import os
import re
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_pref.precision import PRECISIONS
from sb3_pref.pipeline import AUGMENT_METHODS, QUERY_METHODS, REWARD_MODELS, augmenter_classes
from sb3_pref.utils import DataError, atomic_path

# algo -> (module, class); every class takes (policy, env, learning_rate, preferences=, dataset=, n_steps=, ...).
ALGOS = {
    "iql": ("sb3_pref.algos.iql.iql", "IQL"),
    "ipl": ("sb3_pref.algos.ipl.ipl", "IPL"),
    "dppo": ("sb3_pref.algos.dppo.dppo", "DPPO"),
}
# Learners that take the (augmented) preferences directly and train no reward model.
REWARD_FREE_ALGOS = ("ipl", "dppo")
DEFAULT_HYPERPARAMS = Path(__file__).resolve().parent.parent / "zoo" / "hyperparams"
# Keys that are ours (not a constructor argument of the stage's class).
_OWN_KEYS = {
    "data": {"source", "n_episodes", "n_steps", "seed", "policy"},
    "feedback": {"n_feedback", "segment_length", "seed", "teacher", "query", "oprl"},
    "score": set(),
    "augmentation": {"method"},
    "reward": {"model", "normalize", "pt"},
    "algo": {"n_timesteps", "policy", "policy_kwargs", "log_interval"},
    "eval": {"eval_freq", "eval_episodes", "final_eval_episodes", "n_eval_envs"},
}
# Constructor arguments that the pipeline or the zoo sets itself.
_RESERVED = {
    "self",
    "args",
    "kwargs",
    "random_state",
    "seed",
    "env",
    "policy",
    "verbose",
    "device",
    "dataset",
    "_init_setup_model",
}
_RESERVED_IN = {
    "data": {"env_name", "out", "force", "progress"},
    "reward": {"kind"},  # set by reward.model
    "algo": {"n_steps", "preferences"},  # set by <algo>.n_timesteps and by the pipeline
}


class ConfigError(DataError):
    """Bad command-line or hyperparameter input."""


def sections(algo: str) -> tuple[str, ...]:
    """The hyperparameter sections: the pipeline's, the algorithm's own (named after it), eval.

    ``reward`` is accepted (and ignored) for the reward-free algorithms, so one conf file serves a whole grid.
    """
    return ("data", "feedback", "score", "augmentation", "reward", algo, "eval")


def algo_class(algo: str) -> Any:
    import importlib

    module, name = ALGOS[algo]
    return getattr(importlib.import_module(module), name)


def _kind(section: str) -> str:
    return "algo" if section in ALGOS else section


# ---------------------------------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The rl-zoo flags plus the preference flags."""
    parser.add_argument("--algo", type=str, default="iql", help=f"RL algorithm ({', '.join(ALGOS)})")
    parser.add_argument(
        "--env", type=str, required=True, help="environment name (MetaWorld short name, DMC domain-task, gym id)"
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="gradient steps (overrides iql.n_timesteps)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the score/reward models, augmenter and policy")
    parser.add_argument("-f", "--log-folder", type=str, default="logs", help="log folder")
    parser.add_argument("--eval-freq", type=int, default=None, help="evaluate every N gradient steps (-1: no evaluation)")
    parser.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation")
    parser.add_argument(
        "--n-eval-envs", type=_n_eval_envs_arg, default=None, metavar="N|auto",
        help="evaluation worker processes (1: in this process; auto: 2 on MetaWorld/DMControl with >= 2 CPUs, else 1)",
    )  # fmt: skip
    parser.add_argument(
        "-params", "--hyperparams", type=str, nargs="+", default=[], metavar="KEY:VALUE",
        help="override hyperparameters, e.g. augmentation.z:2.5 n_timesteps:50000",
    )  # fmt: skip
    parser.add_argument("-conf", "--conf-file", type=str, default=None, help="custom hyperparameter yml file")
    parser.add_argument("--device", type=str, default="auto", help="torch device (cpu, cuda, auto)")
    parser.add_argument(
        "--precision", type=str, default=None, choices=PRECISIONS,
        help="matmul precision of the score and reward models and the policy learner (sets score.precision, "
        "reward.precision and <algo>.precision; auto: bf16 where the CPU/GPU has fast bf16, see docs/precision.md)",
    )  # fmt: skip
    parser.add_argument("-P", "--progress", action="store_true", default=False, help="show progress bars")
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: stage lines and training logs")
    pref = parser.add_argument_group("preferences")
    pref.add_argument("--augment", type=str, default=None, choices=AUGMENT_METHODS, help="feedback augmentation method")
    pref.add_argument("--reward", type=str, default=None, choices=REWARD_MODELS, help="reward model (gt: ground truth)")
    pref.add_argument("--n-feedback", type=int, default=None, help="labeled pairs from the scripted teacher (default 500)")
    pref.add_argument(
        "--query", type=str, default=None, choices=QUERY_METHODS,
        help="how the labeled pairs are chosen: random training-split pairs, or OPRL's active selection (same budget)",
    )  # fmt: skip
    pref.add_argument(
        "--feedback-file", type=str, default=None,
        help="labels to use instead of the scripted teacher: .csv/.parquet, LiRE .txt or ranked list, Uni-RLHF/PT .pkl",
    )  # fmt: skip
    pref.add_argument("--dataset", type=str, default=None, help="offline dataset (.npz, LiRE .pkl, D4RL .hdf5, Minari folder)")
    pref.add_argument(
        "--no-cache", action="store_true", default=False, help="recompute every stage (do not read or write the cache)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zoo/train.py", description="Offline preference-based RL: the pipeline and a policy."
    )
    add_arguments(parser)
    return parser


# ---------------------------------------------------------------------------------------------- hyperparameters
def deep_update(base: dict[str, Any], other: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated recursively with ``other`` (a new dict)."""
    out = copy.deepcopy(base)
    for key, value in (other or {}).items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise ConfigError("hyperparameter file not found", path)
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({exc})", path) from exc
    if not isinstance(data, dict):
        raise ConfigError("must hold a mapping of env names (and 'default') to sections", path)
    return data


def _env_entry(table: dict[str, Any], env: str, path: Path) -> dict[str, Any] | None:
    names = [env, _canonical_env(env)]
    for name in names:
        if name in table:
            entry = table[name] or {}
            if not isinstance(entry, dict):
                raise ConfigError(f"entry {name!r} must be a mapping of sections", path)
            return entry
    return None


def hyperparams_path(algo: str) -> Path:
    """``<algo>.yml``: next to the package in a source checkout, else under ``./zoo/hyperparams`` or
    ``./hyperparams`` (a wheel does not ship the zoo folder)."""
    candidates = [DEFAULT_HYPERPARAMS, Path("zoo") / "hyperparams", Path("hyperparams")]
    for folder in candidates:
        if (folder / f"{algo}.yml").exists():
            return folder / f"{algo}.yml"
    raise ConfigError(
        f"no {algo}.yml found in {', '.join(str(c) for c in candidates)}; pass -conf FILE or run from the repo root"
    )


def load_hyperparams(algo: str, env: str, conf_file: str | None = None) -> tuple[dict[str, Any], str]:
    """``default`` updated with the env's entry of ``zoo/hyperparams/<algo>.yml``, then with ``conf_file``.

    Returns the config and where it came from. A conf file holds either env entries (and/or ``default``) or
    sections directly.
    """
    try:
        path = hyperparams_path(algo)
        table = _read_yaml(path)
    except ConfigError:
        if conf_file is None:
            raise
        path, table = Path(f"{algo}.yml (not found)"), {"default": {}}
    if "default" not in table:
        raise ConfigError("has no 'default' entry", path)
    config = deep_update({}, table["default"])
    entry = _env_entry(table, env, path)
    origin = f"{path.name}:{'default' if entry is None else env}"
    if entry is not None:
        config = deep_update(config, entry)
    if conf_file is not None:
        cpath = Path(conf_file)
        custom = _read_yaml(cpath)
        if set(custom) <= set(sections(algo)) | set(ALGOS):
            config = deep_update(config, _own_sections(custom, algo, cpath))
        else:
            config = deep_update(config, _own_sections(custom.get("default") or {}, algo, cpath))
            custom_entry = _env_entry(custom, env, cpath)
            if custom_entry is None and "default" not in custom:
                raise ConfigError(f"has neither an entry for {env!r}, a 'default' entry, nor sections {sections(algo)}", cpath)
            config = deep_update(config, _own_sections(custom_entry or {}, algo, cpath))
        origin += f" + {cpath}"
    return config, origin


def _own_sections(entry: dict[str, Any], algo: str, path: Path) -> dict[str, Any]:
    """``entry`` without the sections of other algorithms, so one conf file can serve IQL, IPL and DPPO runs.

    A conf file that configures another algorithm but not ``algo`` is refused: its step budget would not apply.
    """
    others = [k for k in entry if k in ALGOS and k != algo]
    if others and algo not in entry:
        raise ConfigError(
            f"sets {', '.join(others)} but has no {algo!r} section, so its settings (e.g. n_timesteps) would not apply "
            f"to --algo {algo}; add an {algo!r} section (zoo/hyperparams/cpu_grid.yml has one for every algorithm)",
            path,
        )
    return {k: v for k, v in entry.items() if k not in others}


def parse_value(text: str) -> Any:
    """A command-line value: int, float, bool, null, list/dict (YAML flow) or string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def allowed_keys(section: str) -> set[str]:
    """The keys a section accepts: ours plus the constructor arguments of the class(es) it configures."""
    own = _OWN_KEYS[_kind(section)]
    keys = set(own)
    for cls in _section_classes(section):
        keys |= {n for n, p in inspect.signature(cls).parameters.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
    return keys - (_RESERVED - own) - _RESERVED_IN.get(_kind(section), set())


def _section_classes(section: str) -> list[Any]:
    if section in ("score", "reward"):
        from sb3_pref.reward.ensemble import RewardEnsemble

        return [RewardEnsemble]
    if section == "augmentation":
        return list(augmenter_classes().values())
    if section in ALGOS:
        return [algo_class(section)]
    if section == "data":
        from sb3_pref.data.collect import collect_dataset

        return [collect_dataset]
    return []


def _suggest(key: str, choices: set[str]) -> str:
    close = difflib.get_close_matches(key, sorted(choices), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def apply_overrides(config: dict[str, Any], overrides: list[str], algo: str = "iql") -> dict[str, Any]:
    """Apply ``section.key:value`` (or ``key:value`` for a key of one section only) overrides."""
    config = copy.deepcopy(config)
    names = sections(algo)
    for item in overrides:
        if ":" not in item:
            raise ConfigError(f"hyperparameter override {item!r} must look like key:value (e.g. augmentation.z:2.5)")
        key, text = item.split(":", 1)
        value = parse_value(text)
        if "." in key:
            section, name = key.split(".", 1)
            if section not in names:
                raise ConfigError(f"unknown hyperparameter section {section!r} in {item!r}{_suggest(section, set(names))}")
        else:
            owners = [s for s in names if key in config.get(s, {})] or [s for s in names if key in allowed_keys(s)]
            if len(owners) > 1:
                raise ConfigError(
                    f"hyperparameter {key!r} is in several sections {owners}; write e.g. {owners[0]}.{key}:{text}"
                )
            if not owners:
                every = {f"{s}.{k}" for s in names for k in allowed_keys(s)} | {k for s in names for k in allowed_keys(s)}
                raise ConfigError(f"unknown hyperparameter {key!r}{_suggest(key, every)}")
            section, name = owners[0], key
        target = config.setdefault(section, {})
        *parents, leaf = name.split(".")  # feedback.oprl.n_rounds: a key of a nested mapping
        for parent in parents:
            if not isinstance(target.get(parent), dict):
                target[parent] = {}
            target = target[parent]
        target[leaf] = value
    return config


def validate_config(config: dict[str, Any], algo: str = "iql") -> None:
    """Every section and key must be known; a typo names the closest key."""
    names = sections(algo)
    for section, values in config.items():
        if section not in names:
            raise ConfigError(f"unknown hyperparameter section {section!r}{_suggest(section, set(names))}")
        if not isinstance(values, dict):
            raise ConfigError(f"hyperparameter section {section!r} must be a mapping, got {values!r}")
        allowed = allowed_keys(section)
        if section == "data":
            continue  # collect_dataset(**kw) takes source-specific keys and checks them itself
        for key in values:
            if key not in allowed:
                raise ConfigError(f"unknown hyperparameter {section}.{key}{_suggest(key, allowed)}")
    teacher = config.get("feedback", {}).get("teacher") or {}
    if teacher:
        from sb3_pref.data.teacher import ScriptedTeacher

        allowed = set(inspect.signature(ScriptedTeacher).parameters) - {"self"}
        for key in teacher:
            if key not in allowed:
                raise ConfigError(f"unknown hyperparameter feedback.teacher.{key}{_suggest(key, allowed)}")
    _validate_query(config)
    _check_n_eval_envs(config.get("eval", {}).get("n_eval_envs"))
    pt = config.get("reward", {}).get("pt") or {}
    if pt:
        from sb3_pref.reward.pt import PTReward

        allowed = set(inspect.signature(PTReward).parameters) - {"self"}
        for key in pt:
            if key not in allowed:
                raise ConfigError(f"unknown hyperparameter reward.pt.{key}{_suggest(key, allowed)}")
    method = config.get("augmentation", {}).get("method", "cuda")
    if method not in AUGMENT_METHODS:
        raise ConfigError(f"unknown augmentation.method {method!r}{_suggest(str(method), set(AUGMENT_METHODS))}")
    model = config.get("reward", {}).get("model", "mr-linear")
    if algo not in REWARD_FREE_ALGOS and model not in REWARD_MODELS:
        raise ConfigError(f"unknown reward.model {model!r}{_suggest(str(model), set(REWARD_MODELS))}")


def _validate_query(config: dict[str, Any]) -> None:
    """``feedback.query`` and the ``feedback.oprl`` keys (OPRLQuerySelector's, its ensemble's RewardEnsemble's)."""
    query = config.get("feedback", {}).get("query", "random")
    if query not in QUERY_METHODS:
        hint = _suggest(str(query), set(QUERY_METHODS))
        raise ConfigError(f"unknown feedback.query {query!r}{hint}; choose one of {', '.join(QUERY_METHODS)}")
    oprl = config.get("feedback", {}).get("oprl") or {}
    if not isinstance(oprl, dict):
        raise ConfigError(f"feedback.oprl must be a mapping of OPRLQuerySelector arguments, got {oprl!r}")
    if not oprl:
        return
    from sb3_pref.reward.active import OPRLQuerySelector

    allowed = set(inspect.signature(OPRLQuerySelector).parameters) - {"n_feedback", "segment_length", "random_state"}
    for key in oprl:
        if key not in allowed:
            raise ConfigError(f"unknown hyperparameter feedback.oprl.{key}{_suggest(key, allowed)}")
    ensemble = oprl.get("ensemble_kwargs") or {}
    if not isinstance(ensemble, dict):
        raise ConfigError(f"feedback.oprl.ensemble_kwargs must be a mapping or null, got {ensemble!r}")
    allowed = allowed_keys("score")
    for key in ensemble:
        if key not in allowed:
            raise ConfigError(f"unknown hyperparameter feedback.oprl.ensemble_kwargs.{key}{_suggest(key, allowed)}")


def resolve_config(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    """Hyperparameters from the yml files, ``-params`` and the dedicated flags, validated."""
    config, origin = load_hyperparams(args.algo, args.env, args.conf_file)
    config = apply_overrides(config, list(args.hyperparams or []), args.algo)
    flags = {
        (args.algo, "n_timesteps"): args.n_timesteps,
        ("eval", "eval_freq"): args.eval_freq,
        ("eval", "eval_episodes"): args.eval_episodes,
        ("eval", "n_eval_envs"): getattr(args, "n_eval_envs", None),
        ("augmentation", "method"): args.augment,
        ("reward", "model"): None if args.algo in REWARD_FREE_ALGOS else args.reward,
        ("feedback", "n_feedback"): args.n_feedback,
        ("feedback", "query"): getattr(args, "query", None),
        ("score", "precision"): getattr(args, "precision", None),
        ("reward", "precision"): None if args.algo in REWARD_FREE_ALGOS else getattr(args, "precision", None),
        (args.algo, "precision"): getattr(args, "precision", None),
    }
    for (section, key), value in flags.items():
        if value is not None:
            config.setdefault(section, {})[key] = value
    if args.algo not in REWARD_FREE_ALGOS and config.get("reward", {}).get("model") == "gt":
        config["augmentation"]["method"] = "none"  # the oracle trains no model: nothing to augment
        config["feedback"]["query"] = "random"  # and uses no labels: nothing to select
    if args.algo in REWARD_FREE_ALGOS and args.reward is not None:
        raise ConfigError(f"--algo {args.algo} learns from the preferences directly; --reward does not apply")
    validate_config(config, args.algo)
    return config, origin


def stage_kwargs(config: dict[str, Any], section: str, target: Any = None) -> dict[str, Any]:
    """A section's constructor kwargs (our own keys removed), limited to what ``target`` accepts."""
    values = {k: v for k, v in config.get(section, {}).items() if k not in _OWN_KEYS[_kind(section)]}
    if target is None:
        return values
    params = inspect.signature(target).parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return values
    return {k: v for k, v in values.items() if k in params}


def _n_eval_envs_arg(text: str) -> int | str:
    """``--n-eval-envs``: a positive integer or ``auto``."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'auto', got {text!r}")
    return value


def _check_n_eval_envs(value: Any) -> None:
    if value is not None and value != "auto" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError(f"eval.n_eval_envs must be a positive integer or 'auto', got {value!r}")


def n_eval_envs(value: Any, env: str) -> int:
    """``eval.n_eval_envs`` as a number of worker processes (1: in-process); ``auto`` or null picks
    ``sb3_pref.evaluation.default_n_envs(env)``."""
    _check_n_eval_envs(value)
    if value is None or value == "auto":
        from sb3_pref.evaluation import default_n_envs

        return default_n_envs(env)
    return value


def eval_policy_kwargs(value: Any) -> dict[str, Any]:
    """rl-zoo ``policy_kwargs``: a dict, or a string like ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``."""
    if value is None:
        return {}
    if isinstance(value, dict):
        return value
    import torch.nn as nn

    try:
        result = eval(str(value), {"__builtins__": {}}, {"dict": dict, "nn": nn})  # rl-zoo evaluates this string too
    except Exception as exc:
        raise ConfigError(f"iql.policy_kwargs {value!r} cannot be evaluated ({exc})") from exc
    if not isinstance(result, dict):
        raise ConfigError(f"iql.policy_kwargs must evaluate to a dict, got {type(result).__name__}")
    return result


# ---------------------------------------------------------------------------------------------- checks and folders
def _canonical_env(env: str) -> str:
    try:
        from sb3_pref.envs import make as make_module
    except ImportError:
        return env
    canonical = getattr(make_module, "canonical_name", None)
    if canonical is None:
        return env
    try:
        name = str(canonical(env))
    except Exception:
        return env
    return re.sub(r"-v\d+$", "", name) if name.endswith("-v3") else name


def _suite(env: str) -> str:
    from sb3_pref.envs.make import env_suite

    return str(env_suite(env))


def check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}{_suggest(algo, set(ALGOS))}; available: {', '.join(ALGOS)}")


def check_env(env: str) -> None:
    """Build the env once (cheap) so an unknown name fails before any long stage."""
    from sb3_pref.envs.make import make_env

    try:
        e = make_env(env)
    except DataError:
        raise  # already names the env and the closest known names
    except (KeyError, ValueError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        raise ConfigError(f"unknown env {env!r}: {msg}") from exc
    except Exception as exc:
        if type(exc).__module__.startswith("gymnasium"):
            raise ConfigError(f"unknown env {env!r}: {exc}") from exc
        raise
    e.close()


def new_run_dir(log_folder: str | os.PathLike, algo: str, env: str) -> Path:
    """``<log_folder>/<algo>/<env>_<id>`` with id = 1 + the largest existing id; created, never reused."""
    base = Path(log_folder) / algo
    base.mkdir(parents=True, exist_ok=True)
    pattern = re.compile(rf"^{re.escape(env)}_(\d+)$")
    ids = [int(m.group(1)) for p in base.iterdir() if (m := pattern.match(p.name))]
    run_id = max(ids, default=0) + 1
    while True:
        path = base / f"{env}_{run_id}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            run_id += 1


def write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(json.loads(json.dumps(data, default=_json_default)), sort_keys=False))


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return repr(value)


# ---------------------------------------------------------------------------------------------- the run
def _log(args: argparse.Namespace, text: str) -> None:
    if args.verbose:
        print(f"[sb3-pref] {text}", flush=True)


def run(args: argparse.Namespace) -> int:
    """Validate everything, run the pipeline, train, evaluate; write the run folder."""
    from sb3_pref import pipeline as pl

    t_start = time.perf_counter()
    # Every check of the input runs before the run folder is made and before any long stage.
    check_algo(args.algo)
    config, origin = resolve_config(args)
    check_env(args.env)
    method = config["augmentation"].get("method", "cuda")
    reward = None if args.algo in REWARD_FREE_ALGOS else config["reward"].get("model", "mr-linear")
    if args.dataset is not None and not Path(args.dataset).exists():
        raise DataError("dataset file not found", args.dataset)
    query = config["feedback"].get("query", "random")
    if query == "oprl":
        if args.feedback_file is not None:
            raise ConfigError(
                "--query oprl selects its own pairs and has the scripted teacher label them; it cannot use --feedback-file"
            )
        if method in pl.TEACHER_AUGMENTERS:
            raise ConfigError(f"--query oprl cannot be combined with --augment {method}, which spends the label budget itself")
        try:
            pl.check_oprl_kwargs(
                int(config["feedback"].get("n_feedback", 500)), int(config["feedback"].get("segment_length", 25)),
                **_oprl_kwargs(config),
            )  # fmt: skip
        except ValueError as exc:
            raise ConfigError(f"feedback.oprl: {exc}") from exc
    feedback_format = None
    if args.feedback_file is not None:
        feedback_format = pl.detect_feedback_format(args.feedback_file)
        if method in pl.TEACHER_AUGMENTERS and reward != "gt":
            raise ConfigError(
                f"--augment {method} spends the label budget on scripted-teacher queries; it cannot use --feedback-file"
            )
    progress = pl._Progress(args.verbose)
    segment_length = int(config["feedback"].get("segment_length", 25))
    what = "loading" if args.dataset else f"collecting or loading the cached {args.env} dataset"
    with progress.stage("dataset", what) as note:
        data_kwargs = {k: v for k, v in config.get("data", {}).items() if v is not None}
        dataset = pl.load_dataset(args.env, args.dataset, **data_kwargs)
        note["info"] = f"{dataset.n_episodes} episodes, {len(dataset)} transitions"
    preferences = None
    if args.feedback_file is not None:
        with progress.stage("labels", f"reading {args.feedback_file} ({feedback_format})") as note:
            preferences = pl.load_feedback(args.feedback_file, dataset, segment_length)
            note["info"] = f"{len(preferences)} pairs"
        if reward == "gt":
            _log(args, "note: --reward gt uses ground-truth rewards; the feedback file is checked, not used")

    run_dir = new_run_dir(args.log_folder, args.algo, args.env)
    _log(args, f"run folder {run_dir} (hyperparameters from {origin})")
    (run_dir / "command.txt").write_text(_command_line(args) + "\n")
    resolved = {"algo": args.algo, "env": args.env, "seed": args.seed, "device": args.device,
                "dataset": args.dataset, "feedback_file": args.feedback_file, "feedback_format": feedback_format,
                "hyperparams_origin": origin, **config}  # fmt: skip
    write_yaml(run_dir / "config.yml", resolved)
    try:
        summary = _train(args, config, run_dir, dataset, preferences, progress)
    except BaseException as exc:
        write_json(run_dir / "failed.json", {"error": f"{type(exc).__name__}: {exc}"})
        raise
    summary["total_seconds"] = time.perf_counter() - t_start
    write_json(run_dir / "summary.json", summary)
    success = "n/a" if summary["success_rate"] is None else f"{summary['success_rate']:.3f}"
    _log(args, f"success_rate {success}, mean_return {summary['mean_return']:.2f} -> {run_dir}")
    return 0


def _command_line(args: argparse.Namespace) -> str:
    argv = list(getattr(args, "_argv", None) or sys.argv[1:])
    prog = sys.argv[0] if sys.argv and sys.argv[0] else "zoo/train.py"
    if Path(prog).name == "sb3-pref":
        return shlex.join(["sb3-pref", *argv])
    return shlex.join(["python", prog, *argv])


def _train(
    args: argparse.Namespace,
    config: dict[str, Any],
    run_dir: Path,
    dataset: Any,
    preferences: Any,
    progress: Any,
) -> dict[str, Any]:
    import torch
    from stable_baselines3.common.logger import configure

    from sb3_pref import pipeline as pl
    from sb3_pref.envs.make import make_env
    from sb3_pref.envs.make import EnvRecipe
    from sb3_pref.evaluation import BatchedEvalCallback, Evaluator

    seed = int(args.seed)
    reward_free = args.algo in REWARD_FREE_ALGOS
    feedback, reward_cfg, aug_cfg = config["feedback"], config.get("reward", {}), config["augmentation"]
    method = aug_cfg.get("method", "cuda")
    reward = None if reward_free else reward_cfg.get("model", "mr-linear")
    segment_length = int(feedback.get("segment_length", 25))
    query = "random" if reward == "gt" else feedback.get("query", "random")

    augment_kwargs = _augment_kwargs(config, method)
    reward_kwargs = {} if reward is None else _reward_kwargs(config, reward)
    score_kwargs = stage_kwargs(config, "score")
    if args.device != "auto":
        score_kwargs, reward_kwargs = (
            _with_device(score_kwargs, args.device, "score"),
            _with_device(reward_kwargs, args.device, reward or "gt"),
        )
    result = pl.run_pipeline(
        args.env, dataset, preferences, method, reward, seed,
        n_feedback=int(feedback.get("n_feedback", 500)), segment_length=segment_length,
        feedback_seed=int(feedback.get("seed", 0)), teacher_kwargs=feedback.get("teacher") or {},
        score_kwargs=score_kwargs, augment_kwargs=augment_kwargs, reward_kwargs=reward_kwargs,
        normalize=reward_cfg.get("normalize"), cache=not args.no_cache, verbose=args.verbose, relabel_rewards=False,
        query=query, oprl_kwargs=_oprl_kwargs(config) if query == "oprl" else None,
    )  # fmt: skip
    if reward_free:  # IPL / DPPO learn from the (augmented) pairs; the env carries no learned reward
        train_env = make_env(args.env, seed=seed)
    else:
        train_env = pl.wrap_env(make_env(args.env, seed=seed), result, verbose=args.verbose)  # the relabel stage
    timings = dict(progress.timings)
    timings.update({k: v for k, v in result.timings.items() if k != "dataset"})

    # Stage outputs.
    if result.preferences is not None:
        result.preferences.save(run_dir / "feedback.csv")
    if result.augmented is not None:
        result.augmented.save(run_dir / "augmented_preferences.csv")
    if result.reward_model is not None:
        pl._save_model(result.reward_model, run_dir / "reward_model.pt")
    diagnostics = dict(result.diagnostics)
    heatmap = diagnostics.get("heatmap")
    if heatmap and Path(heatmap).exists():
        shutil.copyfile(heatmap, run_dir / "heatmap.png")
        diagnostics["heatmap"] = "heatmap.png"
    diagnostics.update(_model_diagnostics(result))
    diagnostics.update(
        {"augment": method, "reward": reward, "query": query, "cache_hits": result.cache_hits,
         "cache_keys": result.cache_keys, "timings": timings}
    )  # fmt: skip
    write_json(run_dir / "diagnostics.json", diagnostics)

    # Policy.
    algo_cls = algo_class(args.algo)
    algo_cfg = config[args.algo]
    n_timesteps = int(algo_cfg.get("n_timesteps", 300_000))
    algo_kwargs = stage_kwargs(config, args.algo, algo_cls)
    params = inspect.signature(algo_cls).parameters
    if "n_steps" in params:
        algo_kwargs["n_steps"] = n_timesteps
    if reward_free:
        algo_kwargs.update(preferences=result.refined, dataset=result.dataset)
        if "segment_length" in params:
            algo_kwargs.setdefault("segment_length", segment_length)
    model = algo_cls(
        algo_cfg.get("policy", "MlpPolicy"), train_env, seed=seed, device=args.device, verbose=args.verbose,
        policy_kwargs=eval_policy_kwargs(algo_cfg.get("policy_kwargs")), **algo_kwargs,
    )  # fmt: skip
    model.set_logger(configure(str(run_dir), ["stdout", "csv"] if args.verbose else ["csv"]))
    eval_cfg = config.get("eval", {})
    eval_freq = int(eval_cfg.get("eval_freq") or -1)
    n_final = int(eval_cfg.get("final_eval_episodes") or eval_cfg.get("eval_episodes") or 10)
    # One batched evaluator for the evaluations during training and the final one: its env copies (and worker
    # processes, eval.n_eval_envs) are made once. Episode i of an evaluation is reset with seed + 1000 + i (the
    # same episodes at every evaluation), of the final evaluation with seed + 2000 + i (docs/zoo.md#evaluation).
    recipe = EnvRecipe(args.env, seed + 1000)  # make_env(args.env, seed=seed + 1000), made by the evaluator
    evaluator = Evaluator(recipe, n_envs=n_eval_envs(eval_cfg.get("n_eval_envs"), args.env))
    try:
        callback = None
        if eval_freq > 0:
            callback = BatchedEvalCallback(
                evaluator, n_eval_episodes=int(eval_cfg.get("eval_episodes", 10)), eval_freq=eval_freq,
                log_path=str(run_dir), deterministic=True, seed=seed + 1000, verbose=args.verbose,
            )  # fmt: skip
        with progress.stage(args.algo, f"{n_timesteps} gradient steps"):
            torch.manual_seed(seed)
            log_interval = max(1, min(int(algo_cfg.get("log_interval") or 1000), n_timesteps))
            model.learn(total_timesteps=n_timesteps, callback=callback, log_interval=log_interval, progress_bar=args.progress)
        model.save(run_dir / f"{args.env}.zip")

        with progress.stage("evaluate", f"{n_final} episodes") as note:
            scores = evaluator.evaluate(model, n_episodes=n_final, seed=seed + 2000)
            success = scores.get("success_rate", float("nan"))
            note["info"] = f"success_rate {success:.3f}, mean_return {scores['mean_return']:.2f}"
    finally:
        evaluator.close()
    timings.update({k: progress.timings[k] for k in (args.algo, "evaluate")})
    success_rate = float(scores.get("success_rate", float("nan")))
    if _suite(args.env) == "dmc":  # DMControl defines no success; the paper reports returns
        success_rate = None
    return {
        "env": args.env, "algo": args.algo, "augment": method, "reward": reward, "query": query, "seed": seed,
        "n_timesteps": n_timesteps,
        "success_rate": success_rate, "mean_return": float(scores["mean_return"]),
        "std_return": float(scores.get("std_return", float("nan"))), "n_eval_episodes": n_final,
        "agreement": diagnostics.get("agreement"), "kl": diagnostics.get("kl"), "timings": timings,
    }  # fmt: skip


def _augment_kwargs(config: dict[str, Any], method: str) -> dict[str, Any]:
    if method == "none":
        return {}
    target = augmenter_classes().get(method)
    kwargs = stage_kwargs(config, "augmentation", target)
    params = inspect.signature(target).parameters if target is not None else {}
    if "segment_length" in params:
        kwargs.setdefault("segment_length", int(config["feedback"].get("segment_length", 25)))
    if method in ("lire", "seqrank"):
        # LiRE and SeqRank spend the label budget on teacher queries.
        for name in ("n_queries", "budget", "n_feedback", "label_budget"):
            if name in params:
                kwargs.setdefault(name, int(config["feedback"].get("n_feedback", 500)))
                break
    return kwargs


def _oprl_kwargs(config: dict[str, Any]) -> dict[str, Any]:
    """``OPRLQuerySelector`` arguments from ``feedback.oprl``; a null ``ensemble_kwargs`` means the score section's
    ensemble (the pipeline fills it in)."""
    kwargs = {k: v for k, v in (config["feedback"].get("oprl") or {}).items() if not (k == "ensemble_kwargs" and v is None)}
    if kwargs.get("ensemble_kwargs") is not None:
        kwargs["ensemble_kwargs"] = dict(kwargs["ensemble_kwargs"])
    return kwargs


def _reward_kwargs(config: dict[str, Any], reward: str) -> dict[str, Any]:
    if reward == "gt":
        return {}
    if reward == "pt":
        kwargs = dict(config["reward"].get("pt") or {})
        if "precision" in config["reward"]:  # reward.precision (--precision) applies to PT too
            kwargs.setdefault("precision", config["reward"]["precision"])
        return kwargs
    from sb3_pref.reward.ensemble import RewardEnsemble

    kwargs = stage_kwargs(config, "reward", RewardEnsemble)
    kwargs["kind"] = "linear" if reward == "mr-linear" else "exp"
    return kwargs


def _with_device(kwargs: dict[str, Any], device: str, which: str) -> dict[str, Any]:
    if which == "gt":
        return kwargs
    if which == "pt":
        from sb3_pref.reward.pt import PTReward as target
    else:
        from sb3_pref.reward.ensemble import RewardEnsemble as target
    if "device" in inspect.signature(target).parameters:
        return {**kwargs, "device": device}
    return kwargs


def _model_diagnostics(result: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, model in (("score", result.score_model), ("reward", result.reward_model)):
        for attr in ("train_accuracy_", "val_accuracy_"):
            value = getattr(model, attr, None) if model is not None else None
            if value is not None:
                out[f"{name}_{attr.rstrip('_')}"] = float(np.mean(value))
    return out


def main(argv: list[str] | None = None) -> int:
    """``zoo/train.py`` entry point (``sb3-pref train`` goes through sb3_pref.cli)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args._argv = argv
    try:
        return int(run(args) or 0)
    except (DataError, FileExistsError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"zoo/train.py: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
