"""The zoo's hyperparameters: ``zoo/hyperparams/<algo>.yml`` (packaged), a ``-conf`` file, ``-params`` overrides and
the dedicated flags, resolved into a checked ``RunConfig``; the checks of the algorithm, env and ``--env-kwargs``
that run before anything is written.
"""

from __future__ import annotations

import argparse
import copy
import re
from importlib.resources import files
from pathlib import Path
from typing import Any

import yaml

from sb3_pref import safe_yaml
from sb3_pref.algos import ALGOS, learns_from_preferences
from sb3_pref.augment import AUGMENTERS
from sb3_pref.data.collect import collect_dataset
from sb3_pref.envs.make import canonical_name, env_suite, make_env
from sb3_pref.evaluation import default_n_envs
from sb3_pref.pipeline import config as cfg
from sb3_pref.pipeline.config import ConfigError, parameters, suggest
from sb3_pref.registry import load_entry_points, load_plugins
from sb3_pref.reward import REWARD_MODELS
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import DataError
from sb3_pref.zoo.config import RUN_KEYS, AlgoConfig, EvalConfig, RunConfig, parse_policy_kwargs


def sections(algo: str) -> tuple[str, ...]:
    """The hyperparameter sections: the pipeline's, the algorithm's own (named after it), eval.

    ``reward`` is accepted (and ignored) for the reward-free algorithms, so one conf file serves a whole grid.
    """
    return ("data", "feedback", "score", "augmentation", "reward", algo, "eval")


def load_parts(imports: list[str] | None) -> None:
    """The plugins: ``--import`` modules and the ``sb3_pref.plugins`` entry points."""
    load_entry_points()
    load_plugins(imports)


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
    data = safe_yaml.load_file(path) or {}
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


def packaged_hyperparams(name: str) -> Path | None:
    """``sb3_pref/hyperparams/<name>`` (package data; ``zoo/hyperparams`` in a checkout links to it), or None."""
    resource = files("sb3_pref").joinpath("hyperparams", name)
    return Path(str(resource)) if resource.is_file() else None


def hyperparams_path(algo: str) -> Path:
    """``<algo>.yml`` of the installed package: the paper's defaults, found from any directory."""
    path = packaged_hyperparams(f"{algo}.yml")
    if path is None:
        raise ConfigError(f"no {algo}.yml among the packaged hyperparameter files (sb3_pref/hyperparams); pass -conf FILE")
    return path


def conf_path(conf_file: str) -> Path:
    """A ``-conf`` file: a path, or the name of a packaged file (``-conf cpu_grid`` or ``cpu_grid.yml``)."""
    path = Path(conf_file)
    if path.exists() or path.parent != Path("."):
        return path
    packaged = packaged_hyperparams(path.name if path.suffix else f"{path.name}.yml")
    return packaged if packaged is not None else path


def load_hyperparams(
    algo: str, env: str, conf_file: str | None = None, run_keys: dict[str, Any] | None = None
) -> tuple[dict[str, Any], str]:
    """``default`` updated with the env's entry of ``zoo/hyperparams/<algo>.yml``, then with ``conf_file``.

    Returns the config and where it came from. A conf file holds either env entries (and/or ``default``) or
    sections directly; a run's ``config.yml`` also holds the run's own keys (``seed``, ``dataset``, ...), which go
    into ``run_keys``.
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
        cpath = conf_path(conf_file)
        custom = _read_yaml(cpath)
        if set(custom) & set(RUN_KEYS) and set(custom) - set(RUN_KEYS) <= set(sections(algo)) | set(ALGOS):
            own = {k: custom.pop(k) for k in list(custom) if k in RUN_KEYS}
            if own.get("algo") not in (None, algo):
                raise ConfigError(f"is the config of an --algo {own['algo']} run, not {algo}", cpath)
            if run_keys is not None:
                run_keys.update(own)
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
        return safe_yaml.loads(text)  # an alias or a deep nest is refused; a syntax error leaves a string
    except yaml.YAMLError:
        return text


def allowed_keys(section: str) -> set[str]:
    """The keys a section accepts (for bare ``-params key:value``): ours plus the arguments of the parts it
    configures (every registered augmenter for ``augmentation``)."""
    if section in ALGOS:
        return set(AlgoConfig.OWN) | set(parameters(ALGOS[section])) - cfg.RESERVED - AlgoConfig.SET_BY_ZOO
    if section == "eval":
        return set(EvalConfig().to_dict())
    if section == "feedback":
        return set(cfg.FeedbackConfig().to_dict())
    if section == "data":
        return set(parameters(collect_dataset)) - cfg.RESERVED - {"env_name", "out", "force", "progress"} | {"seed"}
    if section == "score":
        return set(parameters(RewardEnsemble)) - cfg.RESERVED
    if section == "reward":
        return {"model", "normalize", *REWARD_MODELS} | set(parameters(RewardEnsemble)) - cfg.RESERVED - {"kind"}
    if section == "augmentation":
        return {"method"}.union(*(set(parameters(c)) for c in AUGMENTERS.values())) - cfg.RESERVED
    return set()


def _suggest(key: str, choices: set[str]) -> str:
    return suggest(key, choices)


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
            if algo in owners:  # as in rl-zoo, a bare key is the algorithm's (learning_rate, batch_size, ...)
                owners = [algo]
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


def resolve_config(args: argparse.Namespace) -> tuple[RunConfig, str]:
    """The run's typed config from the yml files, ``-params`` and the dedicated flags, checked in full (every key,
    type and range; the device; the policy_kwargs) before anything is written or trained."""
    run_keys: dict[str, Any] = {}
    config, origin = load_hyperparams(args.algo, args.env, args.conf_file, run_keys)
    config = apply_overrides(config, list(args.hyperparams or []), args.algo)
    reward_free = learns_from_preferences(args.algo)
    flags = {
        (args.algo, "n_timesteps"): args.n_timesteps,
        ("eval", "eval_freq"): args.eval_freq,
        ("eval", "eval_episodes"): args.eval_episodes,
        ("eval", "n_eval_envs"): getattr(args, "n_eval_envs", None),
        ("augmentation", "method"): args.augment,
        ("reward", "model"): None if reward_free else args.reward,
        ("feedback", "n_feedback"): args.n_feedback,
        ("feedback", "query"): getattr(args, "query", None),
        (args.algo, "log_interval"): _positive_or_none(getattr(args, "log_interval", None)),
        ("score", "precision"): getattr(args, "precision", None),
        ("reward", "precision"): None if reward_free else getattr(args, "precision", None),
        (args.algo, "precision"): getattr(args, "precision", None),
    }
    for (section, key), value in flags.items():
        if value is not None:
            if not isinstance(config.setdefault(section, {}), dict):
                raise ConfigError(f"hyperparameter section {section!r} must be a mapping, got {config[section]!r}")
            config[section][key] = value
    if reward_free and args.reward is not None:
        raise ConfigError(f"--algo {args.algo} learns from the preferences directly; --reward does not apply")
    for section, values in config.items():
        if section not in sections(args.algo) and section not in ALGOS:
            raise ConfigError(f"unknown hyperparameter section {section!r}{_suggest(section, set(sections(args.algo)))}")
        if not isinstance(values, dict) and values is not None:
            raise ConfigError(f"hyperparameter section {section!r} must be a mapping, got {values!r}")
    seed = args.seed if args.seed is not None else run_keys.get("seed", 0)
    device = args.device if args.device is not None else run_keys.get("device", "auto")
    if args.dataset is None and run_keys.get("dataset"):
        args.dataset = run_keys["dataset"]
    if args.feedback_file is None and run_keys.get("feedback_file"):
        args.feedback_file = run_keys["feedback_file"]
    args.seed, args.device = seed, device
    # a run's config.yml given back with -conf: its env kwargs and trained agent, unless the flags are given
    for key in ("env_kwargs", "eval_env_kwargs"):
        if not getattr(args, key, None) and run_keys.get(key):
            setattr(args, f"_conf_{key}", dict(run_keys[key]))
    if not getattr(args, "trained_agent", "") and run_keys.get("trained_agent"):
        args.trained_agent = run_keys["trained_agent"]
    run_config = RunConfig.from_dict(
        args.algo, args.env, config, seed=seed, device=device, dataset=args.dataset, feedback_file=args.feedback_file,
        cache=not args.no_cache,
    ).validate()  # fmt: skip
    return run_config, origin


def _positive_or_none(value: Any) -> Any:
    """``--log-interval``: a positive value overrides ``<algo>.log_interval``; -1 (keep) and -2 (none) do not."""
    return value if value is not None and value > 0 else None


def n_eval_envs(value: Any, env: str) -> int:
    """``eval.n_eval_envs`` as a number of worker processes (1: in-process); ``auto`` or null picks
    ``sb3_pref.evaluation.default_n_envs(env)``."""
    if value is None or value == "auto":
        return default_n_envs(env)
    return value


def eval_policy_kwargs(value: Any, algo: str = "iql") -> dict[str, Any]:
    """rl-zoo ``policy_kwargs``: a dict, or a string like ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``,
    parsed (never evaluated) by ``sb3_pref.zoo.config.parse_policy_kwargs``."""
    return parse_policy_kwargs(value, f"{algo}.policy_kwargs")


def _canonical_env(env: str) -> str:
    try:
        name = str(canonical_name(env))
    except Exception:
        return env
    return re.sub(r"-v\d+$", "", name) if name.endswith("-v3") else name


def _suite(env: str) -> str:
    return str(env_suite(env))


def check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ConfigError(ALGOS.unknown_message(algo))


def check_env(env: str, env_kwargs: dict[str, Any] | None = None, flag: str = "--env-kwargs") -> tuple[Any, Any]:
    """Build the env once (cheap) so an unknown name (or a bad --env-kwargs) fails before any long stage; returns
    its observation and action spaces."""
    try:
        e = make_env(env, **(env_kwargs or {}))
    except DataError:
        raise  # already names the env and the closest known names
    except TypeError as exc:
        raise ConfigError(f"{flag} {env_kwargs}: {exc}") from exc
    except (KeyError, ValueError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        raise ConfigError(f"unknown env {env!r}: {msg}") from exc
    except Exception as exc:
        if type(exc).__module__.startswith("gymnasium"):
            raise ConfigError(f"unknown env {env!r}: {exc}") from exc
        raise
    spaces = (e.observation_space, e.action_space)
    e.close()
    return spaces


def parse_env_kwargs(items: list[str] | None, flag: str = "--env-kwargs", example: str = "max_episode_steps:200") -> dict[str, Any]:
    """``--env-kwargs key:value ...`` (values as in -params: numbers, booleans, null, YAML lists and dicts)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if ":" not in item:
            raise ConfigError(f"{flag} {item!r} must look like key:value (e.g. {example})")
        key, text = item.split(":", 1)
        out[key] = parse_value(text)
    return out
