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
import warnings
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

    for flag in ("n_trials", "n_jobs", "n_startup_trials", "max_total_trials", "n_evaluations"):
        value = getattr(args, flag, None)
        if value is not None and value < 1:
            raise DataError(f"must be a positive integer, got {value}", field=f"--{flag.replace('_', '-')}")
    base = copy.copy(args)
    base.optimize_hyperparameters = False
    config, _ = resolve_config(copy.copy(base))
    n_evaluations = getattr(args, "n_evaluations", None)
    if n_evaluations is not None:  # rl-zoo: every n_timesteps // n_evaluations steps, instead of --eval-freq
        base.eval_freq = max(1, config.algo.n_timesteps // n_evaluations)
        config, _ = resolve_config(copy.copy(base))
    if config.eval.eval_freq <= 0:
        raise DataError("-optimize prunes on the in-training evaluations: set --eval-freq (or eval.eval_freq) > 0")
    params = applicable(SEARCH_SPACE, config)
    folder = Path(args.log_folder) / args.algo / f"{args.env}_optimize"
    trials_folder = Path(args.optimization_log_path) if getattr(args, "optimization_log_path", None) else folder
    name = args.study_name or f"{args.algo}_{args.env}_{config.pipeline.augmentation.method}"
    sampler = make_sampler(args.sampler, args.n_startup_trials, args.seed or 0)
    pruner = make_pruner(args.pruner, args.n_startup_trials, config.eval.eval_freq)
    study = optuna.create_study(
        study_name=name, storage=args.storage, sampler=sampler, pruner=pruner, direction="maximize", load_if_exists=True
    )

    def objective(trial: Any) -> float:
        trial_args = copy.copy(base)
        trial_args.hyperparams = [*list(base.hyperparams or []), *suggest(trial, params)]
        trial_args.log_folder = str(trials_folder / f"trial_{trial.number}")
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
    max_total = getattr(args, "max_total_trials", None)
    if max_total is not None:  # rl-zoo: counted over the whole study, running trials of other processes included
        counted = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.PRUNED)
        if len(study.get_trials(deepcopy=False, states=counted)) < max_total:
            stop = optuna.study.MaxTrialsCallback(max_total, states=counted)
            study.optimize(objective, n_jobs=args.n_jobs, callbacks=[stop])
    else:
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
    if not getattr(args, "no_optim_plots", False):
        write_plots(study, folder)
    print(f"[sb3-pref] best trial {best.number}: {best.value:.3f} with {best.params}; -conf {folder / 'best.yml'}")
    return 0


def make_sampler(name: str, n_startup_trials: int, seed: int) -> Any:
    """rl-zoo's samplers: ``tpe`` (multivariate TPE), ``random``, ``auto`` (OptunaHub's AutoSampler)."""
    import optuna

    if name == "tpe":
        return optuna.samplers.TPESampler(n_startup_trials=n_startup_trials, seed=seed, multivariate=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "auto":  # not part of optuna: rl-zoo loads it from the OptunaHub registry, so do we
        try:
            import optunahub
        except ImportError as exc:
            raise DataError("--sampler auto is OptunaHub's AutoSampler (as in rl-zoo): pip install optunahub") from exc
        try:
            return optunahub.load_module("samplers/auto_sampler").AutoSampler(seed=seed)
        except Exception as exc:  # it is downloaded from github.com/optuna/optunahub-registry on first use
            raise DataError(f"--sampler auto: OptunaHub's AutoSampler could not be loaded ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc  # fmt: skip
    raise DataError(f"unknown sampler {name!r}; choose one of tpe, random, auto", field="--sampler")


def make_pruner(name: str, n_startup_trials: int, eval_freq: int) -> Any:
    """rl-zoo's pruners, counted in gradient steps (a trial reports at every evaluation, every ``eval_freq``
    steps): ``median`` after ``n_startup_trials`` trials, ``halving`` (successive halving from the first evaluation,
    reduction factor 4), ``none``."""
    import optuna

    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=eval_freq)
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=eval_freq, reduction_factor=4, min_early_stopping_rate=0)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise DataError(f"unknown pruner {name!r}; choose one of halving, median, none", field="--pruner")


def write_plots(study: Any, folder: Path) -> list[Path]:
    """rl-zoo's two plots of a study (it shows them; here they are saved): ``optimization_history.png`` and
    ``param_importances.png``. One that cannot be made (too few complete trials) is skipped with a note."""
    import matplotlib
    import optuna

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as optuna_plots

    written = []
    for name, plot in (("optimization_history", optuna_plots.plot_optimization_history),
                       ("param_importances", optuna_plots.plot_param_importances)):  # fmt: skip
        try:
            with warnings.catch_warnings():  # optuna marks its matplotlib plots experimental
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                ax = plot(study)
        except (ValueError, RuntimeError, ImportError) as exc:
            print(f"[sb3-pref] no {name}.png: {exc}")
            continue
        path = folder / f"{name}.png"
        ax.figure.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(path)
    return written


def trial_hyperparams(storage: str | None, study_name: str | None, trial_id: int) -> list[str]:
    """``--trial-id N``: trial N's values of a stored study as ``-params`` overrides (rl-zoo's ``load_trial``)."""
    if storage is None or study_name is None:
        raise DataError("--trial-id needs --storage and --study-name (the study that holds the trial)")
    try:
        import optuna
    except ImportError as exc:
        raise DataError("--trial-id needs optuna: pip install 'sb3-pref[optuna]'") from exc
    try:
        study = optuna.load_study(study_name=study_name, storage=storage)
    except KeyError as exc:
        raise DataError(f"no study {study_name!r} in {storage}", field="--study-name") from exc
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    if trial_id not in trials:
        held = f"trials 0..{max(trials)}" if trials else "no trials"
        raise DataError(f"study {study_name!r} has no trial {trial_id} ({held})", field="--trial-id")
    return [f"{k}:{v!r}" if isinstance(v, float) else f"{k}:{v}" for k, v in trials[trial_id].params.items()]
