"""``sb3-pref train`` / ``python zoo/train.py``: the whole pipeline and a policy, rl-baselines3-zoo style.

``Experiment`` is rl-zoo's ``ExperimentManager`` for preference-based runs, in named phases::

    read_hyperparameters   the yml files, -params and the flags -> a checked RunConfig; the env is built once
    build_pipeline         the dataset and the labels, read and checked; the run folder
    setup_experiment       the pipeline's stages (score, augment, reward, relabel), the training env, the model
    create_callbacks       the batched evaluator, BatchedEvalCallback, the resume points, checkpoints
    learn                  the policy's gradient steps
    save                   the model, then the final evaluation and summary.json
    optimize               -optimize: an Optuna search over runs instead of one run (sb3_pref.zoo.optimize)

A run goes to ``<log-folder>/<algo>/<env>_<id>/`` (a new id every time; a folder is never overwritten) and holds the
model zip, ``config.yml`` (the resolved hyperparameters), ``command.txt``, ``evaluations.npz`` (EvalCallback's format),
``progress.csv`` (SB3 csv logger), the reward model, the labeled and augmented pairs, ``diagnostics.json`` and
``summary.json``. Every check of the input (algo, env, hyperparameter keys, dataset and feedback file) runs before
the first long stage.
"""

from __future__ import annotations

import argparse
import base64
import errno
import importlib
import json
import os
import pickletools
import shlex
import shutil
import socket
import time
import uuid
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.logger import Logger, make_output_format

from sb3_pref.envs.make import EnvRecipe, make_env
from sb3_pref.evaluation import BatchedEvalCallback, Evaluator
from sb3_pref.pipeline import Pipeline, StageResult, detect_feedback_format, wrap_env
from sb3_pref.pipeline.config import ConfigError, parameters
from sb3_pref.utils import DataError, StageEstimate, atomic_path, available_cores, data_root, duration, one_line
from sb3_pref.zoo.config import RunConfig
from sb3_pref.zoo.hyperparams import (
    _suite,
    check_algo,
    check_env,
    load_parts,
    n_eval_envs,
    parse_env_kwargs,
    resolve_config,
)
from sb3_pref.zoo.optimize import optimize, trial_hyperparams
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
    restore_evaluations,
    restore_state,
)
from sb3_pref.zoo.run_folder import (
    RUNNING,
    command_line,
    eval_seeds,
    new_run_dir,
    run_argv,
    run_state,
    write_json,
    write_yaml,
    write_zoo_params,
)


class Experiment:
    """One zoo run from the command line's arguments (``args``, as ``sb3_pref.commands.train`` parses them).

    :param parser: the parser of those arguments; ``--resume`` parses the run's own command line with it
    :param after_eval: called as ``after_eval(step, scores)`` after every evaluation; returning False stops training
    """

    def __init__(self, args: argparse.Namespace, parser: argparse.ArgumentParser, after_eval: Any = None) -> None:
        self.args = args
        self.parser = parser
        self.after_eval = after_eval
        self.point: ResumePoint | None = None
        self.config: RunConfig | None = None
        self.origin = ""
        self.env_kwargs: dict[str, Any] = {}
        self.eval_env_kwargs: dict[str, Any] = {}
        self.trained_agent: TrainedAgent | None = None
        self.pipeline: Any = None
        self.feedback_format: str | None = None
        self.run_dir: Path | None = None

    @property
    def eval_seeds(self) -> tuple[int, int]:
        """The first reset seed of the in-training evaluations and of the final one (``run_folder.eval_seeds``)."""
        return eval_seeds(self.config.pipeline.seed, self.config.eval.seed_scheme)

    def log(self, text: str) -> None:
        if self.args.verbose:
            print(f"[sb3-pref] {text}", flush=True)

    # ------------------------------------------------------------------------------------------ the phases
    def run(self) -> int:
        """Every phase in order (or ``optimize``); writes the run folder; 0 on success."""
        t_start = time.perf_counter()
        if getattr(self.args, "resume", None) is not None:
            self.args, self.point = resume_arguments(self.args, self.parser)
        elif self.args.env is None:
            raise ConfigError("the following arguments are required: --env (or --resume RUN_DIR)")
        check_flags(self.args)
        num_threads = getattr(self.args, "num_threads", -1)
        if num_threads > 0:  # rl-zoo sets it before anything else; -1 keeps torch's default
            torch.set_num_threads(num_threads)
        # Every check of the input runs before the run folder is made and before any long stage.
        load_parts(getattr(self.args, "imports", None))
        if getattr(self.args, "optimize_hyperparameters", False):
            return self.optimize()
        self.read_hyperparameters()
        self.build_pipeline()
        run_dir = self.run_dir
        try:
            model, _ = self.setup_experiment()
            evaluator = Evaluator(
                EnvRecipe(self.args.env, self.eval_seeds[0], self.eval_env_kwargs),
                n_envs=n_eval_envs(self.config.eval.n_eval_envs, self.args.env),
            )  # make_env(...) in the evaluator; its copies (and workers) serve every evaluation and the final one
            try:
                callback, eval_callback = self.create_callbacks(model, evaluator)
                self.learn(model, callback, eval_callback)
                summary = self.save(model, evaluator)
            finally:
                evaluator.close()
            summary["total_seconds"] = time.perf_counter() - t_start
            write_json(run_dir / "summary.json", summary)
        except BaseException as exc:
            self._fail(exc)
            raise
        (run_dir / RUNNING).unlink(missing_ok=True)
        remove_resume_points(run_dir)
        success = "n/a" if summary["success_rate"] is None else f"{summary['success_rate']:.3f}"
        self.log(f"success_rate {success}, mean_return {summary['mean_return']:.2f} -> {run_dir}")
        return 0

    def _fail(self, exc: BaseException) -> None:
        """failed.json (what stopped the run) in place of running.json; a full disk becomes one ``DataError``."""
        run_dir = self.run_dir
        full = isinstance(exc, OSError) and exc.errno in DISK_FULL
        error = disk_full_message(exc, run_dir) if full else f"{type(exc).__name__}: {exc}"
        try:
            write_json(run_dir / "failed.json", {"error": error})
        except (OSError, DataError):  # the disk may be too full even for this; the message still goes out
            pass
        (run_dir / RUNNING).unlink(missing_ok=True)
        if full:
            raise DataError(error) from exc

    def read_hyperparameters(self) -> RunConfig:
        """The run's typed config, checked in full; the flags, the data folder and the env are checked too."""
        args = self.args
        parse_env_kwargs(getattr(args, "env_kwargs", None))  # the syntax first, before the yml files are read
        parse_env_kwargs(getattr(args, "eval_env_kwargs", None), "--eval-env-kwargs")
        for flag in ("save_freq", "resume_freq"):
            value = getattr(args, flag, -1)
            if value is not None and value != -1 and value < 1:
                raise ConfigError(f"--{flag.replace('_', '-')} must be a positive integer or -1 (none), got {value}")
        if getattr(args, "tensorboard_log", ""):
            check_tensorboard()
        check_algo(args.algo)
        if getattr(args, "trial_id", None) is not None:  # rl-zoo: the trial's values, then -params
            args.hyperparams = [*trial_hyperparams(args.storage, args.study_name, args.trial_id), *(args.hyperparams or [])]
        self.config, self.origin = resolve_config(args)
        # rl-zoo: --env-kwargs replace the config's env_kwargs; the evaluation env takes --eval-env-kwargs, else those
        given = getattr(args, "env_kwargs", None)
        self.env_kwargs = parse_env_kwargs(given) if given else dict(getattr(args, "_conf_env_kwargs", None) or {})
        given = getattr(args, "eval_env_kwargs", None)
        conf_eval = getattr(args, "_conf_eval_env_kwargs", None)
        self.eval_env_kwargs = (
            parse_env_kwargs(given, "--eval-env-kwargs") if given else dict(conf_eval or self.env_kwargs)
        )
        data_root()  # $SB3_PREF_DATA must be a folder (the dataset and stage cache)
        spaces = check_env(args.env, self.env_kwargs)
        if self.eval_env_kwargs != self.env_kwargs:
            check_env(args.env, self.eval_env_kwargs, "--eval-env-kwargs")
        if getattr(args, "trained_agent", ""):
            self.trained_agent = TrainedAgent.check(args.trained_agent, self.config.algo, *spaces)
        return self.config

    def build_pipeline(self) -> Any:
        """The pipeline with its dataset and labels read and checked (a feedback file against the dataset), then
        the run folder (a new one, or the resumed run's)."""
        args, pc = self.args, self.config.pipeline
        if args.dataset is not None and not args.dataset.startswith("minari:") and not Path(args.dataset).exists():
            raise DataError("dataset file not found", args.dataset)
        if args.feedback_file is not None:
            if pc.feedback.query == "oprl" and not pc.ground_truth:
                raise ConfigError(
                    "--query oprl selects its own pairs and has the scripted teacher label them; it cannot use "
                    "--feedback-file"
                )
            if pc.uses_teacher and not pc.ground_truth:
                raise ConfigError(
                    f"--augment {pc.augmentation.method} spends the label budget on scripted-teacher queries; "
                    "it cannot use --feedback-file"
                )
            self.feedback_format = detect_feedback_format(args.feedback_file, args.trust_pickle)
        self.pipeline = Pipeline(
            pc, args.dataset, args.feedback_file, trust_pickle=args.trust_pickle, allow_mismatch=args.allow_mismatch,
            verbose=args.verbose,
        )  # fmt: skip
        check_batch_size(self.config.algo, len(self.pipeline.dataset()))
        if self.point is not None:  # the point fits this run: its length, its dataset
            check_point(self.point, self.config.algo.n_timesteps, self.pipeline.dataset_fp)
        self.pipeline.labels()  # a feedback file is read and checked against the dataset here
        if args.feedback_file is not None and pc.ground_truth:
            self.log("note: --reward gt uses ground-truth rewards; the feedback file is checked, not used")
        self._open_run_dir()
        return self.pipeline

    def _open_run_dir(self) -> None:
        args, point = self.args, self.point
        owner = {"pid": os.getpid(), "host": socket.gethostname()}
        if point is not None:  # the run's folder, command and config stay as they are
            self.run_dir = point.run_dir
            (self.run_dir / "failed.json").unlink(missing_ok=True)
            write_json(self.run_dir / RUNNING, owner)
            self.log(f"resuming {self.run_dir} at step {point.step}")
            return
        uuid_str = f"_{uuid.uuid4()}" if getattr(args, "uuid", False) else ""  # rl-zoo's -uuid
        self.run_dir = new_run_dir(args.log_folder, args.algo, args.env, uuid_str)
        try:
            write_json(self.run_dir / RUNNING, owner)
            self.log(f"run folder {self.run_dir} (hyperparameters from {self.origin})")
            with atomic_path(self.run_dir / "command.txt") as tmp:
                tmp.write_text(command_line(args) + "\n")
            resolved = {**self.config.to_dict(), "feedback_format": self.feedback_format,
                        "hyperparams_origin": self.origin}  # fmt: skip
            if self.env_kwargs:
                resolved["env_kwargs"] = self.env_kwargs
            if self.eval_env_kwargs != self.env_kwargs:
                resolved["eval_env_kwargs"] = self.eval_env_kwargs
            if self.trained_agent is not None:
                resolved["trained_agent"] = str(self.trained_agent.path)
            write_yaml(self.run_dir / "config.yml", resolved)
            write_zoo_params(self.run_dir / args.env, resolved[args.algo], args)
        except BaseException as exc:
            self._fail(exc)
            raise

    def setup_experiment(self) -> tuple[Any, Any]:
        """The pipeline's stages, their outputs in the run folder, the training env and the model (new, or loaded
        at the resume point)."""
        args, config, run_dir, point = self.args, self.config, self.run_dir, self.point
        pc, algo_cfg = config.pipeline, config.algo
        reward_free = algo_cfg.learns_from_preferences
        result = self.result = self.pipeline.run("augment" if reward_free else "reward")
        if reward_free:  # IPL / DPPO learn from the (augmented) pairs; the env carries no learned reward
            train_env = make_env(args.env, seed=pc.seed, **self.env_kwargs)
        else:  # the relabel stage
            train_env = wrap_env(make_env(args.env, seed=pc.seed, **self.env_kwargs), result, verbose=args.verbose)
        self._save_stage_outputs()

        algo_cls = algo_cfg.algo_class()
        algo_kwargs = algo_cfg.algo_kwargs()
        params = parameters(algo_cls)
        if "n_steps" in params:
            algo_kwargs["n_steps"] = algo_cfg.n_timesteps
        if reward_free:
            algo_kwargs.update(preferences=result.refined, dataset=result.dataset)
            if "segment_length" in params:
                algo_kwargs.setdefault("segment_length", pc.feedback.segment_length)
        model = algo_cls(
            algo_cfg.policy, train_env, seed=pc.seed, device=pc.device, verbose=args.verbose,
            policy_kwargs=algo_cfg.resolved_policy_kwargs(), **algo_kwargs,
        )  # fmt: skip
        if point is not None:  # weights, optimizer states, counters and random streams as at the point (no unpickling)
            restore_state(model, point)
            _restore_losses(model, point, cut_progress(run_dir, point.step))
        elif self.trained_agent is not None:  # -i: its weights and optimizer state, this run's hyperparameters
            self.trained_agent.load_into(model)
        model.set_logger(_logger(args, run_dir, resumed=point is not None))
        return model, train_env

    def _save_stage_outputs(self) -> None:
        result, run_dir, pc = self.result, self.run_dir, self.config.pipeline
        if result.preferences is not None:
            result.preferences.save(run_dir / "feedback.csv")
        if result.augmented is not None:
            result.augmented.save(run_dir / "augmented_preferences.csv")
        if result.reward_model is not None:
            result.reward_model.save(run_dir / "reward_model.pt")
        diagnostics = dict(result.diagnostics)
        heatmap = diagnostics.get("heatmap")
        if heatmap and Path(heatmap).exists():
            with atomic_path(run_dir / "heatmap.png") as tmp:
                shutil.copyfile(heatmap, tmp)
            diagnostics["heatmap"] = "heatmap.png"
        diagnostics.update(_model_diagnostics(result))
        diagnostics["reward_pearson"] = reward_pearson(result)
        diagnostics.update(
            {"augment": pc.augmentation.method, "reward": None if pc.reward is None else pc.reward.model,
             "query": pc.feedback.query, "cache_hits": result.cache_hits, "cache_keys": result.cache_keys,
             "timings": result.timings}
        )  # fmt: skip
        write_json(run_dir / "diagnostics.json", diagnostics)
        self.diagnostics = diagnostics

    def create_callbacks(self, model: Any, evaluator: Evaluator) -> tuple[Any, Any]:
        """(the callback ``learn`` gets, the evaluation callback or None). Every evaluation during training plays
        the same episodes, the final one others (``eval_seeds``: by ``eval.seed_scheme``)."""
        args, eval_cfg, point, run_dir = self.args, self.config.eval, self.point, self.run_dir
        eval_freq = eval_cfg.eval_freq if eval_cfg.eval_freq > 0 else -1
        callbacks: list[Any] = []
        eval_callback = None
        if eval_freq > 0:
            threads, cores = torch.get_num_threads(), available_cores()
            overlap = eval_cfg.overlap_for(threads, evaluator.n_envs, cores)
            if eval_cfg.overlap == "auto" and evaluator.n_envs > 1:
                self.log(f"evaluation: {'beside the training' if overlap else 'synchronous'} (eval.overlap auto: "
                         f"{cores} cores for {threads} torch threads and {evaluator.n_envs} workers)")  # fmt: skip
            eval_callback = BatchedEvalCallback(
                evaluator, n_eval_episodes=eval_cfg.eval_episodes, eval_freq=eval_freq,
                log_path=str(run_dir), deterministic=True, seed=self.eval_seeds[0], verbose=args.verbose,
                best_model_save_path=str(run_dir), after_eval=self.after_eval, overlap=overlap,
            )  # fmt: skip
            callbacks.append(eval_callback)
        resume_freq = eval_freq if getattr(args, "resume_freq", None) is None else args.resume_freq
        if resume_freq > 0:  # after the evaluation, so that a point taken at an evaluation step holds it
            start_dir = point.cwd if point is not None else os.getcwd()  # where the command line's paths start
            callbacks.append(make_resume_callback(run_dir, resume_freq, run_argv(args), start_dir, eval_callback,
                                                  self.config.algo.n_timesteps, self.pipeline.dataset_fp))  # fmt: skip
        if getattr(args, "save_freq", -1) and args.save_freq > 0:
            callbacks.append(CheckpointCallback(args.save_freq, str(run_dir), name_prefix="rl_model", verbose=args.verbose))
        if point is not None:
            if eval_callback is not None:
                for name, values in restore_evaluations(run_dir, point.step).items():
                    setattr(eval_callback, name, values)
                eval_callback.best_mean_reward = point.best_mean_reward
            for cb in callbacks:  # their every-N-steps counters continue from the point
                cb.n_calls = point.step
        return (CallbackList(callbacks) if callbacks else None), eval_callback

    def learn(self, model: Any, callback: Any, eval_callback: Any) -> None:
        args, algo_cfg, point = self.args, self.config.algo, self.point
        n_timesteps = algo_cfg.n_timesteps
        done = 0 if point is None else point.step
        # the first step sets up what the later ones reuse (220 ms against 8 ms a step for IQL on one thread): untimed
        estimate = StageEstimate(args.algo, f"{n_timesteps - done} gradient steps", n_timesteps - done, "steps",
                                 args.verbose, warmup=1)  # fmt: skip
        # overlapped evaluations hold the training only while it waits for them: the first line stands for them
        synchronous = eval_callback if eval_callback is not None and not eval_callback.overlap else None
        tick = _EstimateCallback(estimate, synchronous, n_timesteps)
        callback = CallbackList([tick, *([callback] if callback is not None else [])])
        t0 = time.perf_counter()
        if point is None:
            torch.manual_seed(self.config.pipeline.seed)
        # --log-interval -2 (rl-zoo: any value below -1): no training rows in progress.csv
        no_log = getattr(args, "log_interval", -1) < -1
        log_interval = 0 if no_log else max(1, min(algo_cfg.log_interval, n_timesteps))
        self.num_threads = torch.get_num_threads()
        model.learn(total_timesteps=n_timesteps - done, callback=callback, log_interval=log_interval,
                    progress_bar=args.progress, reset_num_timesteps=point is None)  # fmt: skip
        if eval_callback is not None and eval_callback.stopped:
            self.log(f"{args.algo}: stopped after {model.num_timesteps} steps (the search pruned this trial)")
        self.pipeline.record(StageResult(args.algo, model, time.perf_counter() - t0))
        held = "" if eval_callback is None else f" (evaluations held it {eval_callback.wait_seconds:.1f} s)"
        self.log(f"{args.algo}: done in {time.perf_counter() - t0:.1f} s{held}")

    def save(self, model: Any, evaluator: Evaluator) -> dict[str, Any]:
        """The model zip, then the final evaluation; returns the summary."""
        args, config, point, result = self.args, self.config, self.point, self.result
        pc, eval_cfg = config.pipeline, config.eval
        model.save(self.run_dir / f"{args.env}.zip")
        n_final = eval_cfg.n_final
        per_episode = evaluator.seconds_per_episode  # of the last in-training evaluation
        estimate = "" if per_episode is None else f", about {duration(per_episode * n_final)} (as the last evaluation)"
        self.log(f"evaluate: {n_final} episodes{estimate} ...")
        t0 = time.perf_counter()
        scores = evaluator.evaluate(model, n_episodes=n_final, seed=self.eval_seeds[1])
        success = scores.get("success_rate", float("nan"))
        self.pipeline.record(StageResult("evaluate", scores, time.perf_counter() - t0))
        self.log(f"evaluate: done in {time.perf_counter() - t0:.1f} s "
                 f"(success_rate {success:.3f}, mean_return {scores['mean_return']:.2f})")  # fmt: skip
        success_rate = float(scores.get("success_rate", float("nan")))
        if _suite(args.env) == "dmc":  # DMControl defines no success; the paper reports returns
            success_rate = None
        diagnostics = self.diagnostics
        return {
            "env": args.env, "algo": args.algo, "augment": pc.augmentation.method,
            "reward": None if pc.reward is None else pc.reward.model, "query": pc.feedback.query, "seed": pc.seed,
            "n_timesteps": config.algo.n_timesteps, "resumed_at_step": None if point is None else point.step,
            "success_rate": success_rate, "mean_return": float(scores["mean_return"]),
            "std_return": float(scores.get("std_return", float("nan"))), "n_eval_episodes": n_final,
            # the start states: final episode i was reset with final_eval_seed + i; the labeled pairs' draw
            "eval_seed_scheme": eval_cfg.seed_scheme, "final_eval_seed": self.eval_seeds[1],
            "feedback_seed": pc.feedback.seed,
            "agreement": diagnostics.get("agreement"), "kl": diagnostics.get("kl"),
            "reward_pearson": diagnostics["reward_pearson"], "dataset_fingerprint": self.pipeline.dataset_fp,
            # what ran, not what was asked: "auto" is bf16 on a CPU with fast bf16 matmuls and fp32 elsewhere
            "precision": {"reward": getattr(result.reward_model, "precision_", None),
                          "policy": getattr(model, "precision_", None)},
            # the ensembles' training step that ran (autograd or fused), None where the stage did not run
            "update": {"score": getattr(result.score_model, "update_", None),
                       "reward": getattr(result.reward_model, "update_", None)},
            # the GEMM route of each fused update that ran (sb3_pref/gemm.py; mkl for a bf16 one), None where none ran
            "gemm": {"score": _fused_gemm(result.score_model), "reward": _fused_gemm(result.reward_model),
                     "policy": getattr(model, "gemm_", None)},
            "num_threads": self.num_threads,  # torch's intra-op threads while training (--num-threads)
            "trained_agent": None if self.trained_agent is None else str(self.trained_agent.path),
            "timings": result.timings,
        }  # fmt: skip

    def optimize(self) -> int:
        """``-optimize``: an Optuna search, each trial a run of its own (``sb3_pref.zoo.optimize``)."""
        return optimize(self.args, resolve_config, self._trial)

    def _trial(self, args: argparse.Namespace, after_eval: Any = None) -> int:
        return Experiment(args, self.parser, after_eval).run()


def _fused_gemm(ensemble: Any) -> str | None:
    """The GEMM route of an ensemble's fused training step, None if it trained another way (or did not train)."""
    return getattr(ensemble, "gemm_", None) if getattr(ensemble, "update_", None) == "fused" else None


def run(args: argparse.Namespace, parser: argparse.ArgumentParser, after_eval: Any = None) -> int:
    """``Experiment(args, parser, after_eval).run()``."""
    return Experiment(args, parser, after_eval).run()


# ---------------------------------------------------------------------------------------------- resuming
def resume_arguments(
    args: argparse.Namespace, parser: argparse.ArgumentParser
) -> tuple[argparse.Namespace, ResumePoint]:
    """``--resume RUN_DIR``: the arguments of the run's own command line (its ``resume.json``), parsed by ``parser``,
    with relative paths taken from the directory it started in and the run's ``config.yml`` as ``-conf``; checked
    before any work."""
    run_dir = Path(args.resume)
    if not run_dir.is_dir():
        raise DataError("run folder not found (--resume)", run_dir)
    typed = ("resume", "verbose", "command", "trust_pickle", "allow_mismatch", "imports")  # trust: check_trust_flags
    given = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in typed}
    defaults = vars(parser.parse_args([]))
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
        resumed = parser.parse_args(point.argv)
    except SystemExit as exc:
        raise DataError(f"the run's command line in {RESUME_JSON} does not parse: {shlex.join(point.argv)}", run_dir) from exc
    if resumed.optimize_hyperparameters or resumed.resume is not None:
        raise DataError(f"the run's command line in {RESUME_JSON} is not one run's: {shlex.join(point.argv)}", run_dir)
    check_trust_flags(resumed, args, run_dir)
    check_run_files(run_dir)
    for name in ("dataset", "feedback_file", "tensorboard_log", "trained_agent"):
        value = getattr(resumed, name, None)
        if value and not value.startswith("minari:") and not Path(value).is_absolute():
            setattr(resumed, name, str(Path(point.cwd) / value))
    resumed.conf_file = str(run_dir / "config.yml")
    resumed.log_folder = str(run_dir.parent.parent)
    resumed.verbose = args.verbose
    resumed.resume = str(run_dir)
    resumed._argv = point.argv
    return resumed, point


# ---------------------------------------------------------------------------------------------- flags
def check_flags(args: argparse.Namespace) -> None:
    """The numeric flags of rl-zoo's train.py, checked before anything is read or written."""
    for flag in ("save_freq", "resume_freq"):
        value = getattr(args, flag, -1)
        if value is not None and value != -1 and value < 1:
            raise ConfigError(f"--{flag.replace('_', '-')} must be a positive integer or -1 (none), got {value}")
    value = getattr(args, "num_threads", -1)
    if value == 0 or value < -1:
        raise ConfigError(f"--num-threads must be a positive integer or -1 (torch's default), got {value}")
    if getattr(args, "log_interval", -1) == 0:
        raise ConfigError("--log-interval must be a positive number of gradient steps, -1 (the yml's "
                          "<algo>.log_interval) or -2 (no training rows), got 0")  # fmt: skip
    agent = getattr(args, "trained_agent", "")
    if agent and getattr(args, "optimize_hyperparameters", False):
        raise ConfigError("-i/--trained-agent continues one run; it cannot be combined with -optimize")


class TrainedAgent:
    """``-i/--trained-agent PATH.zip``: a saved model whose weights (and optimizer state) a run starts from, as
    rl-zoo's ``-i`` continues training. The zip is checked against the run's algorithm and env before any work, from
    its JSON (no pickle is loaded); the weights go in with ``set_parameters`` (tensors only)."""

    def __init__(self, path: Path, obs_stats_fitted: bool) -> None:
        self.path = path
        self.obs_stats_fitted = obs_stats_fitted

    @classmethod
    def check(cls, path_text: str, algo_cfg: Any, observation_space: Any, action_space: Any) -> TrainedAgent:
        path = Path(path_text)
        if path.suffix != ".zip" or not path.is_file():
            raise DataError("-i/--trained-agent must be a saved model (.zip file)", path)
        try:
            with zipfile.ZipFile(path) as archive:
                names = set(archive.namelist())
                data = json.loads(archive.read("data")) if "data" in names else None
        except (zipfile.BadZipFile, ValueError) as exc:
            raise DataError(f"-i/--trained-agent: not a model zip ({exc})", path) from exc
        if not isinstance(data, dict) or "policy.pth" not in names:
            raise DataError("-i/--trained-agent: not a model zip (no data or policy.pth)", path)
        policy_cls = algo_cfg.algo_class().policy_aliases.get(algo_cfg.policy)
        saved = _pickled_class_name((data.get("policy_class") or {}).get(":serialized:"))
        if policy_cls is not None and saved is not None and saved != f"{policy_cls.__module__}.{policy_cls.__qualname__}":
            raise DataError(f"-i/--trained-agent holds a {saved.rsplit('.', 1)[-1]}, not --algo {algo_cfg.name}'s "
                            f"{policy_cls.__name__}", path)  # fmt: skip
        for name, space in (("observation", observation_space), ("action", action_space)):
            shape = (data.get(f"{name}_space") or {}).get("_shape")
            if shape is not None and tuple(shape) != tuple(space.shape):
                raise DataError(f"-i/--trained-agent: its {name} space has shape {tuple(shape)}, the env's is "
                                f"{tuple(space.shape)}", path)  # fmt: skip
        return cls(path, bool(data.get("_obs_stats_fitted", False)))

    def load_into(self, model: Any) -> None:
        try:
            model.set_parameters(str(self.path), exact_match=True, device=model.device)
        except (RuntimeError, ValueError, KeyError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DataError(f"-i/--trained-agent: its weights do not fit this run's policy ({first})", self.path) from exc
        # the weights were trained on the zip's observation statistics: keep them rather than refit on this dataset
        if self.obs_stats_fitted and hasattr(model, "_obs_stats_fitted"):
            model._obs_stats_fitted = True


def _pickled_class_name(serialized: Any) -> str | None:
    """``module.Name`` of a class that SB3 saved pickled by reference, read from the opcodes (nothing is run)."""
    try:
        strings: list[str] = []
        for op, arg, _ in pickletools.genops(base64.b64decode(serialized)):
            if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
                strings.append(arg)
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                return f"{strings[-2]}.{strings[-1]}"
            elif op.name == "GLOBAL":
                return str(arg).replace(" ", ".")
    except (TypeError, ValueError):
        return None
    return None


# ---------------------------------------------------------------------------------------------- pieces
def _logger(args: argparse.Namespace, run_dir: Path, resumed: bool = False) -> Any:
    """SB3's logger: stdout (when verbose) and progress.csv in the run folder (continued when ``resumed``),
    TensorBoard under -tb."""
    formats = [open_progress(run_dir / "progress.csv") if resumed else make_output_format("csv", str(run_dir))]
    if args.verbose:
        formats.insert(0, make_output_format("stdout", str(run_dir)))
    if args.tensorboard_log:
        run_id = run_dir.name[len(args.env) + 1 :].split("_", 1)[0]  # <env>_<id>[_<uuid>]
        tb = Path(args.tensorboard_log) / args.env / f"{args.algo}_{run_id}"
        formats.append(make_output_format("tensorboard", str(tb)))
    return Logger(str(run_dir), formats)


# A write that failed because the disk (or the quota) is full.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full_message(exc: OSError, run_dir: Path) -> str:
    """One line for a write that found the disk full; every file of the run is written atomically, so none is
    left partial at its final path."""
    what = f" (writing {exc.filename})" if exc.filename else ""
    return (f"{run_dir}: no space left on device{what}; the run stopped and no partial file was left in place "
            "(failed.json records this); free some space and start it again")


def check_batch_size(algo_cfg: Any, n_transitions: int) -> None:
    """A batch of transitions (IQL's and IPL's ``batch_size``) is drawn with replacement: more rows than the dataset
    holds would repeat transitions in every step (and a huge one would not fit in memory)."""
    if algo_cfg.name not in ("iql", "ipl"):  # DPPO's batch_size counts windows; another algorithm's is its own
        return
    batch = algo_cfg.kwargs.get("batch_size")
    if isinstance(batch, int) and not isinstance(batch, bool) and batch > n_transitions:
        raise ConfigError(
            f"{algo_cfg.name}.batch_size {batch} is more than the dataset's {n_transitions} transitions; use at most "
            f"{n_transitions}"
        )


def check_tensorboard() -> None:
    """``-tb`` needs the tensorboard package (SB3's logger writes through ``torch.utils.tensorboard``)."""
    try:
        importlib.import_module("torch.utils.tensorboard")
    except ImportError as exc:
        raise ConfigError(
            f"-tb/--tensorboard-log needs the tensorboard package ({one_line(exc, 120)}); pip install tensorboard, "
            "or leave -tb out"
        ) from exc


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


def _restore_losses(model: Any, point: ResumePoint, logged_at_point: bool) -> None:
    """The training losses summed since the last log line, as at the point (the zip leaves them out); zero if that
    line was logged after the point was written."""
    sums = getattr(model, "_loss_sums", None)
    if sums is None or point.loss_sums is None or len(point.loss_sums) != len(sums):
        return
    if logged_at_point:
        sums.zero_()
        model._loss_count = 0
    else:
        sums.copy_(torch.tensor(point.loss_sums, dtype=sums.dtype))
        model._loss_count = point.loss_count


class _EstimateCallback(BaseCallback):
    """Ticks the training's ``StageEstimate`` once per gradient step until it has printed its line. That line
    cannot know what the in-training evaluations will cost, so after the first one a second line gives the time
    with them: ``[sb3-pref] iql: with its 5 evaluations, about 48 min in all (an evaluation holds the training 31 s)``.
    """

    def __init__(self, estimate: StageEstimate, eval_callback: Any = None, n_timesteps: int = 0) -> None:
        super().__init__(verbose=0)
        self.estimate = estimate
        self.eval_callback = eval_callback if estimate.enabled else None
        self.n_timesteps, self.first_step = n_timesteps, n_timesteps - estimate.total
        # a resumed run's evaluations before its resume point are restored into the callback: not this run's
        self.evals_before = len(eval_callback.evaluations_timesteps) if eval_callback is not None else 0

    def _on_step(self) -> bool:
        if self.estimate.enabled:
            self.estimate.tick()
        ev = self.eval_callback
        if ev is not None and len(ev.evaluations_timesteps) > self.evals_before:
            self.eval_callback = None
            self._say_with_evaluations(ev)
        return True

    def _say_with_evaluations(self, ev: Any) -> None:
        step, freq = self.num_timesteps, ev.eval_freq
        # this step's own evaluation (at a multiple of eval_freq) runs after this callback
        to_come = self.n_timesteps // freq - step // freq + (step % freq == 0)
        done = len(ev.evaluations_timesteps) - self.evals_before
        held = ev.wait_seconds / done  # the training's wait at each evaluation so far
        elapsed = time.perf_counter() - self.estimate.start
        rate = (step - self.first_step) / max(elapsed - ev.wait_seconds, 1e-9)
        total = elapsed + (self.n_timesteps - step) / rate + to_come * held
        n_evals = done + to_come
        print(f"[sb3-pref] {self.estimate.name}: with its {n_evals} evaluations, about {duration(total)} in all "
              f"(an evaluation holds the training {duration(held)})", flush=True)  # fmt: skip


def _model_diagnostics(result: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, model in (("score", result.score_model), ("reward", result.reward_model)):
        for attr in ("train_accuracy_", "val_accuracy_"):
            value = getattr(model, attr, None) if model is not None else None
            if value is not None:
                out[f"{name}_{attr.rstrip('_')}"] = float(np.mean(value))
    return out
