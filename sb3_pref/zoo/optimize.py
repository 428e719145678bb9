"""``sb3-pref train -optimize``: an Optuna search over our methods' hyperparameters, as rl-zoo's ``-optimize``.

    sb3-pref train --algo iql --env box-close -optimize --n-trials 20 --sampler tpe --pruner median \\
        --storage sqlite:///box-close.db --study-name box-close-cuda

Each trial is a normal run (its folder under ``<log>/<algo>/<env>_optimize/trial_<n>/``) with the trial's values
as ``-params`` overrides; the stage cache shares the dataset, the labels and the score ensemble between trials.
Every in-training evaluation reports the success rate (the mean return where the task defines no success) to the
pruner. The best trial's complete ``config.yml`` is copied to ``<log>/<algo>/<env>_optimize/best.yml``, which
``-conf`` takes. With ``--storage`` pointing at a shared database, processes on several machines work on one study
(Optuna's own distributed mode).
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable

from sb3_pref.pipeline.config import parameters
from sb3_pref.utils import DataError


@dataclass(frozen=True)
class Param:
    """One searched hyperparameter: ``section.key`` (``algo.`` means the run's algorithm section)."""

    key: str
    kind: str  # "float", "int" or "categorical"
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: int | None = None
    choices: tuple[Any, ...] = ()


# The search space (docs/zoo.md#tuning): CUDA's margin, bucket count and pair budget, the reward model's epochs,
# and IQL's temperature, expectile and learning rate.
SEARCH_SPACE: tuple[Param, ...] = (
    Param("augmentation.z", "float", 1.0, 5.0),
    Param("augmentation.k_max", "int", 6, 30, step=2),
    Param("augmentation.n_pairs", "categorical", choices=(2500, 5000, 10000, 20000)),
    Param("reward.n_epochs", "categorical", choices=(50, 100, 200, 300)),
    Param("algo.beta", "float", 0.5, 10.0, log=True),
    Param("algo.expectile", "float", 0.6, 0.9),
    Param("algo.learning_rate", "float", 1e-4, 1e-3, log=True),
)


def applicable(space: tuple[Param, ...], config: Any) -> list[tuple[str, Param]]:
    """``(section.key, param)`` for the parameters the run's method takes (no augmentation keys for ``none``, no
    reward keys for IPL/DPPO)."""
    algo = config.algo.name
    out = []
    taken = set().union(*(parameters(c) for c in config.pipeline.augmentation.classes()))
    for p in space:
        section, key = p.key.split(".", 1)
        if section == "augmentation" and (key not in taken or config.pipeline.ground_truth):
            continue
        if section == "reward" and (config.pipeline.reward is None or config.pipeline.ground_truth):
            continue
        if section == "algo":
            if key not in parameters(config.algo.algo_class()):
                continue
            section = algo
        out.append((f"{section}.{key}", p))
    return out


def suggest(trial: Any, params: list[tuple[str, Param]]) -> list[str]:
    """The trial's values as ``-params`` overrides."""
    out = []
    for name, p in params:
        if p.kind == "float":
            value: Any = trial.suggest_float(name, p.low, p.high, log=p.log)
        elif p.kind == "int":
            value = trial.suggest_int(name, int(p.low), int(p.high), step=p.step or 1)
        else:
            value = trial.suggest_categorical(name, list(p.choices))
        out.append(f"{name}:{value!r}" if isinstance(value, float) else f"{name}:{value}")
    return out


def _metric(summary_or_scores: dict[str, Any]) -> float:
    success = summary_or_scores.get("success_rate")
    return float(success) if success is not None and success == success else float(summary_or_scores["mean_return"])


def optimize(args: argparse.Namespace, resolve_config: Callable[..., Any], run: Callable[..., int]) -> int:
    """Run the study; returns 0. ``resolve_config`` and ``run`` are the zoo's (``sb3_pref.zoo.hyperparams``,
    ``sb3_pref.zoo.experiment.Experiment``): the base config (yml, -conf, -params, flags) is checked before any
    trial, and each trial is one ``run``."""
    try:
        import optuna
    except ImportError as exc:
        raise DataError("-optimize needs optuna: pip install 'sb3-pref[optuna]'") from exc

    for flag in ("n_trials", "n_jobs", "n_startup_trials"):
        if getattr(args, flag) < 1:
            raise DataError(f"must be a positive integer, got {getattr(args, flag)}", field=f"--{flag.replace('_', '-')}")
    base = copy.copy(args)
    base.optimize_hyperparameters = False
    config, _ = resolve_config(copy.copy(base))
    if config.eval.eval_freq <= 0:
        raise DataError("-optimize prunes on the in-training evaluations: set --eval-freq (or eval.eval_freq) > 0")
    params = applicable(SEARCH_SPACE, config)
    folder = Path(args.log_folder) / args.algo / f"{args.env}_optimize"
    name = args.study_name or f"{args.algo}_{args.env}_{config.pipeline.augmentation.method}"
    sampler = (
        optuna.samplers.TPESampler(n_startup_trials=args.n_startup_trials, seed=args.seed or 0)
        if args.sampler == "tpe"
        else optuna.samplers.RandomSampler(seed=args.seed or 0)
    )
    pruner = (
        optuna.pruners.MedianPruner(n_startup_trials=args.n_startup_trials, n_warmup_steps=config.eval.eval_freq)
        if args.pruner == "median"
        else optuna.pruners.NopPruner()
    )
    study = optuna.create_study(
        study_name=name, storage=args.storage, sampler=sampler, pruner=pruner, direction="maximize", load_if_exists=True
    )

    def objective(trial: Any) -> float:
        trial_args = copy.copy(base)
        trial_args.hyperparams = [*list(base.hyperparams or []), *suggest(trial, params)]
        trial_args.log_folder = str(folder / f"trial_{trial.number}")
        trial_args.verbose = 0

        def report(step: int, scores: dict[str, Any]) -> bool:
            trial.report(_metric(scores), step)
            return not trial.should_prune()

        run(trial_args, after_eval=report)
        run_dir = next((Path(trial_args.log_folder) / args.algo).glob(f"{args.env}_*"))
        trial.set_user_attr("run", str(run_dir))
        if trial.should_prune():
            raise optuna.TrialPruned()
        return _metric(json.loads((run_dir / "summary.json").read_text()))

    optuna.logging.set_verbosity(optuna.logging.WARNING if not args.verbose else optuna.logging.INFO)
    study.optimize(objective, n_trials=args.n_trials, n_jobs=args.n_jobs)
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise DataError(f"no trial of study {name!r} completed (all pruned or failed)")
    best = study.best_trial
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(best.user_attrs["run"]) / "config.yml", folder / "best.yml")
    summary = {"study": name, "best_trial": best.number, "best_value": best.value, "best_params": best.params,
               "n_trials": len(study.trials), "n_complete": len(complete),
               "n_pruned": sum(t.state == optuna.trial.TrialState.PRUNED for t in study.trials)}  # fmt: skip
    (folder / "study.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"[sb3-pref] best trial {best.number}: {best.value:.3f} with {best.params}; -conf {folder / 'best.yml'}")
    return 0
