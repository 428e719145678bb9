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

from sb3_pref.algos import ALGOS, learns_from_preferences
from sb3_pref.pipeline.config import RUN_KEYS, ConfigError, RunConfig, parameters, suggest
from sb3_pref.precision import PRECISIONS
from sb3_pref.registry import load_entry_points, load_plugins
from sb3_pref.utils import DataError, atomic_path, to_json
from sb3_pref.zoo.resume import (
    RESUME_JSON,
    ResumePoint,
    check_point,
    check_run_files,
    check_trust_flags,
    cut_progress,
    make_resume_callback,
    open_progress,
    read_resume_point,
    remove_resume_points,
    restore_state,
    restore_evaluations,
)



def algo_class(algo: str) -> Any:
    """The class registered as ``algo`` (``sb3_pref.algos.ALGOS``)."""
    return ALGOS[algo]


def sections(algo: str) -> tuple[str, ...]:
    """The hyperparameter sections: the pipeline's, the algorithm's own (named after it), eval.

    ``reward`` is accepted (and ignored) for the reward-free algorithms, so one conf file serves a whole grid.
    """
    return ("data", "feedback", "score", "augmentation", "reward", algo, "eval")


# ---------------------------------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The rl-zoo flags plus the preference flags."""
    parser.add_argument("--algo", type=str, default="iql", help=f"RL algorithm ({', '.join(ALGOS)}, or one you registered)")
    parser.add_argument(
        "--env", type=str, default=None,
        help="environment name (MetaWorld short name, DMC domain-task, gym id); required unless --resume",
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="gradient steps (overrides iql.n_timesteps)")
    parser.add_argument(
        "--seed", type=int, default=None, help="seed of the score/reward models, augmenter and policy (default 0)"
    )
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
    parser.add_argument("--device", type=str, default=None, help="torch device (auto, cpu, cuda, cuda:N, mps; default auto)")
    parser.add_argument(
        "--precision", type=str, default=None, choices=PRECISIONS,
        help="matmul precision of the score and reward models and the policy learner (sets score.precision, "
        "reward.precision and <algo>.precision; auto: bf16 where the CPU/GPU has fast bf16, see docs/precision.md)",
    )  # fmt: skip
    parser.add_argument("-P", "--progress", action="store_true", default=False, help="show progress bars")
    parser.add_argument(
        "--save-freq", type=int, default=-1, help="save a checkpoint (rl_model_<N>_steps.zip) every N gradient steps"
    )
    parser.add_argument(
        "--resume-freq", type=int, default=None,
        help="write a resume point every N gradient steps (default: at every evaluation; -1: none); docs/zoo.md#resuming",
    )
    parser.add_argument(
        "--resume", type=str, default=None, metavar="RUN_DIR",
        help="continue a killed run from its last resume point, with the run's own command line (no other flags "
        "but --verbose)",
    )
    parser.add_argument(
        "-tb", "--tensorboard-log", type=str, default="", help="TensorBoard log folder (<dir>/<env>/<algo>_<id>)"
    )
    parser.add_argument(
        "--env-kwargs", type=str, nargs="+", default=[], metavar="KEY:VALUE",
        help="keyword arguments of make_env for the training and evaluation envs, e.g. max_episode_steps:200",
    )  # fmt: skip
    opt = parser.add_argument_group("hyperparameter search (Optuna; docs/zoo.md#tuning)")
    opt.add_argument("-optimize", "--optimize-hyperparameters", action="store_true", default=False,
                     help="search the space of sb3_pref.zoo.optimize.SEARCH_SPACE instead of one run")  # fmt: skip
    opt.add_argument("--n-trials", type=int, default=10, help="trials of the search (in this process)")
    opt.add_argument("--n-jobs", type=int, default=1, help="trials run in parallel threads")
    opt.add_argument("--sampler", type=str, default="tpe", choices=("tpe", "random"), help="Optuna sampler")
    opt.add_argument("--pruner", type=str, default="median", choices=("median", "none"), help="Optuna pruner")
    opt.add_argument("--n-startup-trials", type=int, default=3, help="trials before the sampler and pruner act")
    opt.add_argument("--storage", type=str, default=None,
                     help="Optuna storage URL (e.g. sqlite:///study.db): processes sharing it work on one study")  # fmt: skip
    opt.add_argument("--study-name", type=str, default=None, help="study name (default <algo>_<env>_<augment>)")
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: stage lines and training logs")
    add_import_argument(parser)
    pref = parser.add_argument_group("preferences")
    pref.add_argument(
        "--augment", type=str, default=None,
        help="feedback augmentation method (sb3_pref.augment.augment_methods(): none, cuda, random, confidence, "
        "uncertainty, bucket_confidence, lire, seqrank, lire+cuda, ..., or one you registered)",
    )  # fmt: skip
    pref.add_argument(
        "--reward", type=str, default=None,
        help="reward model (mr-linear, mr-exp, pt, gt: the ground truth, or one you registered)",
    )  # fmt: skip
    pref.add_argument("--n-feedback", type=int, default=None, help="labeled pairs from the scripted teacher (default 500)")
    pref.add_argument(
        "--query", type=str, default=None, choices=("random", "oprl"),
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
    add_trust_arguments(pref)


def add_import_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="MODULE",
        help="import MODULE first (repeatable): a module of yours that registers augmenters, reward models or "
        "algorithms (docs/adding-an-augmenter.md); installed packages can use the sb3_pref.plugins entry point",
    )  # fmt: skip


def add_trust_arguments(parser: Any, mismatch: bool = True) -> None:
    parser.add_argument(
        "--trust-pickle", action="store_true", default=False,
        help="load pickled inputs (LiRE .pkl datasets, Uni-RLHF/PT label pickles) in full; by default only numpy "
        "arrays and builtin containers load, because a pickle can run code (docs/formats.md#pickles)",
    )  # fmt: skip
    if mismatch:
        parser.add_argument(
            "--allow-mismatch", action="store_true", default=False,
            help="use a labels file although it records another dataset's fingerprint",
        )  # fmt: skip


def load_parts(imports: list[str] | None) -> None:
    """The plugins: ``--import`` modules and the ``sb3_pref.plugins`` entry points."""
    load_entry_points()
    load_plugins(imports)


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


def packaged_hyperparams(name: str) -> Path | None:
    """``sb3_pref/hyperparams/<name>`` (package data; ``zoo/hyperparams`` in a checkout links to it), or None."""
    from importlib.resources import files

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
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def allowed_keys(section: str) -> set[str]:
    """The keys a section accepts (for bare ``-params key:value``): ours plus the arguments of the parts it
    configures (every registered augmenter for ``augmentation``)."""
    from sb3_pref.pipeline import config as cfg

    if section in ALGOS:
        return set(cfg.AlgoConfig.OWN) | set(parameters(ALGOS[section])) - cfg.RESERVED - cfg.AlgoConfig.SET_BY_ZOO
    if section == "eval":
        return set(cfg.EvalConfig().to_dict())
    if section == "feedback":
        return set(cfg.FeedbackConfig().to_dict())
    if section == "data":
        from sb3_pref.data.collect import collect_dataset

        return set(parameters(collect_dataset)) - cfg.RESERVED - {"env_name", "out", "force", "progress"} | {"seed"}
    from sb3_pref.reward.ensemble import RewardEnsemble

    if section == "score":
        return set(parameters(RewardEnsemble)) - cfg.RESERVED
    if section == "reward":
        from sb3_pref.reward import REWARD_MODELS

        return {"model", "normalize", *REWARD_MODELS} | set(parameters(RewardEnsemble)) - cfg.RESERVED - {"kind"}
    if section == "augmentation":
        from sb3_pref.augment import AUGMENTERS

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
    run_config = RunConfig.from_dict(
        args.algo, args.env, config, seed=seed, device=device, dataset=args.dataset, feedback_file=args.feedback_file,
        cache=not args.no_cache,
    ).validate()  # fmt: skip
    eval_policy_kwargs(run_config.algo.policy_kwargs, args.algo)  # fails here, not after the reward model
    return run_config, origin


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


def n_eval_envs(value: Any, env: str) -> int:
    """``eval.n_eval_envs`` as a number of worker processes (1: in-process); ``auto`` or null picks
    ``sb3_pref.evaluation.default_n_envs(env)``."""
    if value is None or value == "auto":
        from sb3_pref.evaluation import default_n_envs

        return default_n_envs(env)
    return value


def eval_policy_kwargs(value: Any, algo: str = "iql") -> dict[str, Any]:
    """rl-zoo ``policy_kwargs``: a dict, or a string like ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``,
    parsed (never evaluated) by ``sb3_pref.pipeline.config.parse_policy_kwargs``."""
    from sb3_pref.pipeline.config import parse_policy_kwargs

    return parse_policy_kwargs(value, f"{algo}.policy_kwargs")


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
        raise ConfigError(ALGOS.unknown_message(algo))


def check_env(env: str, env_kwargs: dict[str, Any] | None = None) -> None:
    """Build the env once (cheap) so an unknown name (or a bad --env-kwargs) fails before any long stage."""
    from sb3_pref.envs.make import make_env

    try:
        e = make_env(env, **(env_kwargs or {}))
    except DataError:
        raise  # already names the env and the closest known names
    except TypeError as exc:
        raise ConfigError(f"--env-kwargs {env_kwargs}: {exc}") from exc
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
    from sb3_pref.utils import make_dirs

    base = make_dirs(Path(log_folder) / algo)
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
        except OSError as exc:
            raise DataError(f"cannot create the run folder ({exc.strerror or exc})", path) from exc


# A run folder holds this from its start until summary.json or failed.json is written: left behind, it marks a run
# that was killed (run_state tells which).
RUNNING = "running.json"
# episode i of every evaluation during training is reset with seed + EVAL_SEED_OFFSET + i, of the final one with
# seed + FINAL_SEED_OFFSET + i (docs/zoo.md#evaluation)
EVAL_SEED_OFFSET, FINAL_SEED_OFFSET = 1000, 2000


def run_state(run_dir: str | os.PathLike) -> str:
    """``finished`` (summary.json), ``failed`` (failed.json), ``running`` (a live process on this host holds it),
    or ``incomplete`` (killed: neither file, and no live owner)."""
    import socket

    run_dir = Path(run_dir)
    if (run_dir / "summary.json").exists():
        return "finished"
    if (run_dir / "failed.json").exists():
        return "failed"
    try:
        owner = json.loads((run_dir / RUNNING).read_text())
    except (OSError, ValueError):
        return "incomplete"
    if not isinstance(owner, dict):
        return "incomplete"
    if owner.get("host") == socket.gethostname():
        try:
            pid = int(owner["pid"])
            if pid <= 0:  # kill(0 or -1) would ask about a whole group
                return "incomplete"
            os.kill(pid, 0)
            return "running"
        except (OSError, KeyError, ValueError, TypeError, OverflowError):
            return "incomplete"
    return "running"  # another host's run: assume alive


def write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_json(data), indent=2) + "\n")


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(to_json(data), sort_keys=False))


# ---------------------------------------------------------------------------------------------- the run
def _log(args: argparse.Namespace, text: str) -> None:
    if args.verbose:
        print(f"[sb3-pref] {text}", flush=True)


def run(args: argparse.Namespace, after_eval: Any = None) -> int:
    """Validate everything, run the pipeline, train, evaluate; write the run folder. ``-optimize`` runs a search
    instead (``sb3_pref.zoo.optimize``). ``after_eval(step, scores)`` is called after every evaluation (False stops)."""
    from sb3_pref.pipeline import Pipeline, detect_feedback_format

    t_start = time.perf_counter()
    point = None
    if getattr(args, "resume", None) is not None:
        args, point = resume_arguments(args)
    elif args.env is None:
        raise ConfigError("the following arguments are required: --env (or --resume RUN_DIR)")
    # Every check of the input runs before the run folder is made and before any long stage.
    load_parts(getattr(args, "imports", None))
    if getattr(args, "optimize_hyperparameters", False):
        from sb3_pref.zoo.optimize import optimize

        return optimize(args, resolve_config, run)
    env_kwargs = parse_env_kwargs(getattr(args, "env_kwargs", None))
    for flag in ("save_freq", "resume_freq"):
        value = getattr(args, flag, -1)
        if value is not None and value != -1 and value < 1:
            raise ConfigError(f"--{flag.replace('_', '-')} must be a positive integer or -1 (none), got {value}")
    check_algo(args.algo)
    config, origin = resolve_config(args)
    from sb3_pref.utils import data_root

    data_root()  # $SB3_PREF_DATA must be a folder (the dataset and stage cache)
    check_env(args.env, env_kwargs)
    pc = config.pipeline
    if args.dataset is not None and not args.dataset.startswith("minari:") and not Path(args.dataset).exists():
        raise DataError("dataset file not found", args.dataset)
    feedback_format = None
    if args.feedback_file is not None:
        if pc.feedback.query == "oprl" and not pc.ground_truth:
            raise ConfigError(
                "--query oprl selects its own pairs and has the scripted teacher label them; it cannot use --feedback-file"
            )
        if pc.uses_teacher and not pc.ground_truth:
            raise ConfigError(
                f"--augment {pc.augmentation.method} spends the label budget on scripted-teacher queries; "
                "it cannot use --feedback-file"
            )
        feedback_format = detect_feedback_format(args.feedback_file, args.trust_pickle)
    pipeline = Pipeline(
        pc, args.dataset, args.feedback_file, trust_pickle=args.trust_pickle, allow_mismatch=args.allow_mismatch,
        verbose=args.verbose,
    )  # fmt: skip
    pipeline.dataset()
    if point is not None:  # the point fits this run: its length, its dataset
        check_point(point, config.algo.n_timesteps, pipeline.dataset_fp)
    pipeline.labels()  # a feedback file is read and checked against the dataset here
    if args.feedback_file is not None and pc.ground_truth:
        _log(args, "note: --reward gt uses ground-truth rewards; the feedback file is checked, not used")

    import socket

    if point is not None:  # the run's folder, command and config stay as they are
        run_dir = point.run_dir
        (run_dir / "failed.json").unlink(missing_ok=True)
        write_json(run_dir / RUNNING, {"pid": os.getpid(), "host": socket.gethostname()})
        _log(args, f"resuming {run_dir} at step {point.step}")
    else:
        run_dir = new_run_dir(args.log_folder, args.algo, args.env)
        write_json(run_dir / RUNNING, {"pid": os.getpid(), "host": socket.gethostname()})
        _log(args, f"run folder {run_dir} (hyperparameters from {origin})")
        (run_dir / "command.txt").write_text(_command_line(args) + "\n")
        resolved = {**config.to_dict(), "feedback_format": feedback_format, "hyperparams_origin": origin}
        if env_kwargs:
            resolved["env_kwargs"] = env_kwargs
        write_yaml(run_dir / "config.yml", resolved)
        write_zoo_params(run_dir / args.env, resolved[args.algo], args)
    try:
        summary = _train(args, config, run_dir, pipeline, env_kwargs, after_eval, point)
    except BaseException as exc:
        write_json(run_dir / "failed.json", {"error": f"{type(exc).__name__}: {exc}"})
        (run_dir / RUNNING).unlink(missing_ok=True)
        raise
    summary["total_seconds"] = time.perf_counter() - t_start
    write_json(run_dir / "summary.json", summary)
    (run_dir / RUNNING).unlink(missing_ok=True)
    remove_resume_points(run_dir)
    success = "n/a" if summary["success_rate"] is None else f"{summary['success_rate']:.3f}"
    _log(args, f"success_rate {success}, mean_return {summary['mean_return']:.2f} -> {run_dir}")
    return 0


def _run_argv(args: argparse.Namespace) -> list[str]:
    """The run's own arguments (what ``command.txt`` shows after the program name)."""
    return list(getattr(args, "_argv", None) or sys.argv[1:])


def resume_arguments(args: argparse.Namespace) -> tuple[argparse.Namespace, ResumePoint]:
    """``--resume RUN_DIR``: the arguments of the run's own command line (its ``resume.json``), with relative paths
    taken from the directory it started in and the run's ``config.yml`` as ``-conf``; checked before any work."""
    run_dir = Path(args.resume)
    if not run_dir.is_dir():
        raise DataError("run folder not found (--resume)", run_dir)
    typed = ("resume", "verbose", "command", "trust_pickle", "allow_mismatch", "imports")  # trust: check_trust_flags
    given = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in typed}
    defaults = vars(build_parser().parse_args([]))
    extra = sorted(k for k, v in given.items() if k in defaults and v != defaults[k])
    if extra:
        flags = ", ".join("--" + k.replace("_", "-") for k in extra)
        raise ConfigError(f"--resume continues the run with its own command line; it takes no other flags ({flags})")
    state = run_state(run_dir)
    if state == "finished":
        raise DataError("the run has finished (summary.json); there is nothing to resume", run_dir)
    if state == "running":
        owner = json.loads((run_dir / RUNNING).read_text())
        raise DataError(f"the run is still running (pid {owner.get('pid')} on {owner.get('host')})", run_dir)
    point = read_resume_point(run_dir)
    if point is None:
        raise DataError(
            "has no resume point (resume.json): the run was stopped before its first one (written at every "
            "evaluation, --resume-freq); start it again instead", run_dir,
        )  # fmt: skip
    try:
        resumed = build_parser().parse_args(point.argv)
    except SystemExit as exc:
        raise DataError(f"the run's command line in {RESUME_JSON} does not parse: {shlex.join(point.argv)}", run_dir) from exc
    if resumed.optimize_hyperparameters or resumed.resume is not None:
        raise DataError(f"the run's command line in {RESUME_JSON} is not one run's: {shlex.join(point.argv)}", run_dir)
    check_trust_flags(resumed, args, run_dir)
    check_run_files(run_dir)
    for name in ("dataset", "feedback_file", "tensorboard_log"):
        value = getattr(resumed, name, None)
        if value and not value.startswith("minari:") and not Path(value).is_absolute():
            setattr(resumed, name, str(Path(point.cwd) / value))
    resumed.conf_file = str(run_dir / "config.yml")
    resumed.log_folder = str(run_dir.parent.parent)
    resumed.verbose = args.verbose
    resumed.resume = str(run_dir)
    resumed._argv = point.argv
    return resumed, point


def _command_line(args: argparse.Namespace) -> str:
    argv = _run_argv(args)
    if getattr(args, "command", None) == "train":  # sb3-pref train: _argv holds the arguments after "train"
        return shlex.join(["sb3-pref", "train", *argv])
    prog = sys.argv[0] if sys.argv and sys.argv[0] else "zoo/train.py"
    if Path(prog).name == "sb3-pref":
        return shlex.join(["sb3-pref", *argv])
    return shlex.join(["python", prog, *argv])


def parse_env_kwargs(items: list[str] | None) -> dict[str, Any]:
    """``--env-kwargs key:value ...`` (values as in -params: numbers, booleans, null, YAML lists and dicts)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if ":" not in item:
            raise ConfigError(f"--env-kwargs {item!r} must look like key:value (e.g. max_episode_steps:200)")
        key, text = item.split(":", 1)
        out[key] = parse_value(text)
    return out


def write_zoo_params(folder: Path, algo_section: dict[str, Any], args: argparse.Namespace) -> None:
    """rl-zoo's ``<env>/config.yml`` (the algorithm's hyperparameters, sorted) and ``<env>/args.yml`` (the command
    line's arguments, sorted), written as rl-zoo writes them, so its enjoy and push tools can read the run."""
    from collections import OrderedDict

    from sb3_pref.utils import make_dirs

    make_dirs(folder)
    hyperparams = OrderedDict((k, to_json(algo_section[k])) for k in sorted(algo_section))
    arguments = {k: v for k, v in vars(args).items() if not k.startswith("_")}
    ordered = OrderedDict((k, to_json(arguments[k])) for k in sorted(arguments))
    for name, data in (("config.yml", hyperparams), ("args.yml", ordered)):
        with atomic_path(folder / name) as tmp:
            tmp.write_text(yaml.dump(data))


def _logger(args: argparse.Namespace, run_dir: Path, resumed: bool = False) -> Any:
    """SB3's logger: stdout (when verbose) and progress.csv in the run folder (continued when ``resumed``),
    TensorBoard under -tb."""
    from stable_baselines3.common.logger import Logger, make_output_format

    formats = [open_progress(run_dir / "progress.csv") if resumed else make_output_format("csv", str(run_dir))]
    if args.verbose:
        formats.insert(0, make_output_format("stdout", str(run_dir)))
    if args.tensorboard_log:
        tb = Path(args.tensorboard_log) / args.env / f"{args.algo}_{run_dir.name.rsplit('_', 1)[-1]}"
        formats.append(make_output_format("tensorboard", str(tb)))
    return Logger(str(run_dir), formats)


def _train(
    args: argparse.Namespace,
    config: RunConfig,
    run_dir: Path,
    pipeline: Any,
    env_kwargs: dict[str, Any] | None = None,
    after_eval: Any = None,
    point: ResumePoint | None = None,
) -> dict[str, Any]:
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    from sb3_pref.envs.make import EnvRecipe, make_env
    from sb3_pref.evaluation import BatchedEvalCallback, Evaluator
    from sb3_pref.pipeline import StageResult, wrap_env

    pc, algo_cfg, eval_cfg = config.pipeline, config.algo, config.eval
    seed = pc.seed
    reward_free = algo_cfg.learns_from_preferences
    method = pc.augmentation.method
    reward = None if pc.reward is None else pc.reward.model
    query = pc.feedback.query
    result = pipeline.run("augment" if reward_free else "reward")
    env_kwargs = dict(env_kwargs or {})
    if reward_free:  # IPL / DPPO learn from the (augmented) pairs; the env carries no learned reward
        train_env = make_env(args.env, seed=seed, **env_kwargs)
    else:
        train_env = wrap_env(make_env(args.env, seed=seed, **env_kwargs), result, verbose=args.verbose)  # relabel stage

    # Stage outputs.
    if result.preferences is not None:
        result.preferences.save(run_dir / "feedback.csv")
    if result.augmented is not None:
        result.augmented.save(run_dir / "augmented_preferences.csv")
    if result.reward_model is not None:
        result.reward_model.save(run_dir / "reward_model.pt")
    diagnostics = dict(result.diagnostics)
    heatmap = diagnostics.get("heatmap")
    if heatmap and Path(heatmap).exists():
        shutil.copyfile(heatmap, run_dir / "heatmap.png")
        diagnostics["heatmap"] = "heatmap.png"
    diagnostics.update(_model_diagnostics(result))
    diagnostics["reward_pearson"] = reward_pearson(result)
    diagnostics.update(
        {"augment": method, "reward": reward, "query": query, "cache_hits": result.cache_hits,
         "cache_keys": result.cache_keys, "timings": result.timings}
    )  # fmt: skip
    write_json(run_dir / "diagnostics.json", diagnostics)

    # Policy.
    algo_cls = algo_cfg.algo_class()
    n_timesteps = algo_cfg.n_timesteps
    algo_kwargs = algo_cfg.algo_kwargs()
    params = parameters(algo_cls)
    if "n_steps" in params:
        algo_kwargs["n_steps"] = n_timesteps
    if reward_free:
        algo_kwargs.update(preferences=result.refined, dataset=result.dataset)
        if "segment_length" in params:
            algo_kwargs.setdefault("segment_length", pc.feedback.segment_length)
    model = algo_cls(
        algo_cfg.policy, train_env, seed=seed, device=pc.device, verbose=args.verbose,
        policy_kwargs=eval_policy_kwargs(algo_cfg.policy_kwargs, args.algo), **algo_kwargs,
    )  # fmt: skip
    if point is not None:  # weights, optimizer states, counters and random streams as at the point (no unpickling)
        restore_state(model, point)
        _restore_losses(model, point, cut_progress(run_dir, point.step))
    model.set_logger(_logger(args, run_dir, resumed=point is not None))
    eval_freq = eval_cfg.eval_freq if eval_cfg.eval_freq > 0 else -1
    n_final = eval_cfg.n_final
    # One batched evaluator for the evaluations during training and the final one: its env copies (and worker
    # processes, eval.n_eval_envs) are made once. Every evaluation during training plays the same episodes
    # (EVAL_SEED_OFFSET), the final one others (FINAL_SEED_OFFSET).
    recipe = EnvRecipe(args.env, seed + EVAL_SEED_OFFSET, env_kwargs)  # make_env(...), by the evaluator
    evaluator = Evaluator(recipe, n_envs=n_eval_envs(eval_cfg.n_eval_envs, args.env))
    try:
        callbacks: list[Any] = []
        eval_callback = None
        if eval_freq > 0:
            eval_callback = BatchedEvalCallback(
                evaluator, n_eval_episodes=eval_cfg.eval_episodes, eval_freq=eval_freq,
                log_path=str(run_dir), deterministic=True, seed=seed + EVAL_SEED_OFFSET, verbose=args.verbose,
                best_model_save_path=str(run_dir), after_eval=after_eval,
            )  # fmt: skip
            callbacks.append(eval_callback)
        resume_freq = eval_freq if getattr(args, "resume_freq", None) is None else args.resume_freq
        if resume_freq > 0:  # after the evaluation, so that a point taken at an evaluation step holds it
            callbacks.append(make_resume_callback(run_dir, resume_freq, _run_argv(args), _start_dir(args, point),
                                                  eval_callback, n_timesteps, pipeline.dataset_fp))  # fmt: skip
        if getattr(args, "save_freq", -1) and args.save_freq > 0:
            callbacks.append(CheckpointCallback(args.save_freq, str(run_dir), name_prefix="rl_model", verbose=args.verbose))
        done = 0 if point is None else point.step
        if point is not None:
            if eval_callback is not None:
                for name, values in restore_evaluations(run_dir, done).items():
                    setattr(eval_callback, name, values)
                eval_callback.best_mean_reward = point.best_mean_reward
            for cb in callbacks:  # their every-N-steps counters continue from the point
                cb.n_calls = done
        callback = CallbackList(callbacks) if callbacks else None
        _log(args, f"{args.algo}: {n_timesteps - done} gradient steps ...")
        t0 = time.perf_counter()
        if point is None:
            torch.manual_seed(seed)
        log_interval = max(1, min(algo_cfg.log_interval, n_timesteps))
        model.learn(total_timesteps=n_timesteps - done, callback=callback, log_interval=log_interval,
                    progress_bar=args.progress, reset_num_timesteps=point is None)  # fmt: skip
        if eval_callback is not None and eval_callback.stopped:
            _log(args, f"{args.algo}: stopped after {model.num_timesteps} steps (the search pruned this trial)")
        pipeline.record(StageResult(args.algo, model, time.perf_counter() - t0))
        _log(args, f"{args.algo}: done in {time.perf_counter() - t0:.1f} s")
        model.save(run_dir / f"{args.env}.zip")

        _log(args, f"evaluate: {n_final} episodes ...")
        t0 = time.perf_counter()
        scores = evaluator.evaluate(model, n_episodes=n_final, seed=seed + FINAL_SEED_OFFSET)
        success = scores.get("success_rate", float("nan"))
        pipeline.record(StageResult("evaluate", scores, time.perf_counter() - t0))
        _log(args, f"evaluate: done in {time.perf_counter() - t0:.1f} s "
                   f"(success_rate {success:.3f}, mean_return {scores['mean_return']:.2f})")  # fmt: skip
    finally:
        evaluator.close()
    success_rate = float(scores.get("success_rate", float("nan")))
    if _suite(args.env) == "dmc":  # DMControl defines no success; the paper reports returns
        success_rate = None
    return {
        "env": args.env, "algo": args.algo, "augment": method, "reward": reward, "query": query, "seed": seed,
        "n_timesteps": n_timesteps, "resumed_at_step": None if point is None else point.step,
        "success_rate": success_rate, "mean_return": float(scores["mean_return"]),
        "std_return": float(scores.get("std_return", float("nan"))), "n_eval_episodes": n_final,
        "agreement": diagnostics.get("agreement"), "kl": diagnostics.get("kl"),
        "reward_pearson": diagnostics["reward_pearson"], "dataset_fingerprint": pipeline.dataset_fp,
        # what ran, not what was asked: "auto" is bf16 on a CPU with fast bf16 matmuls and fp32 elsewhere
        "precision": {"reward": getattr(result.reward_model, "precision_", None),
                      "policy": getattr(model, "precision_", None)},
        "timings": result.timings,
    }  # fmt: skip


def reward_pearson(result: Any) -> float | None:
    """Pearson correlation of the learned per-step reward (the relabeled dataset) with the ground-truth reward, the
    paper's Table 12 measure; None without a learned reward (``gt``, IPL, DPPO) or when either is constant."""
    if result.reward_model is None or result.rewards is None:
        return None
    learned = np.asarray(result.rewards, dtype=np.float64)
    truth = np.asarray(result.dataset.rewards, dtype=np.float64)
    if learned.shape != truth.shape or learned.std() == 0 or truth.std() == 0:
        return None
    return float(np.corrcoef(learned, truth)[0, 1])


def _start_dir(args: argparse.Namespace, point: ResumePoint | None) -> str:
    """The directory the run's command line was given in (its relative paths are relative to it)."""
    return point.cwd if point is not None else os.getcwd()


def _restore_losses(model: Any, point: ResumePoint, logged_at_point: bool) -> None:
    """The training losses summed since the last log line, as at the point (the zip leaves them out); zero if that
    line was logged after the point was written."""
    import torch

    sums = getattr(model, "_loss_sums", None)
    if sums is None or point.loss_sums is None or len(point.loss_sums) != len(sums):
        return
    if logged_at_point:
        sums.zero_()
        model._loss_count = 0
    else:
        sums.copy_(torch.tensor(point.loss_sums, dtype=sums.dtype))
        model._loss_count = point.loss_count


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
