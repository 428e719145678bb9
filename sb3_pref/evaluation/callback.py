"""``BatchedEvalCallback``: SB3's ``EvalCallback`` on the batched evaluator, optionally beside the training."""

from __future__ import annotations

import io
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_pref.evaluation.evaluator import Evaluator, PendingEvaluation
from sb3_pref.evaluation.workers import EnvSource, _check_count
from sb3_pref.utils import atomic_path


@dataclass
class _InFlight:
    """An evaluation started at ``step`` and not yet recorded: its result, the model zip of that step (for
    ``best_model.zip``) and what waits for the result (``then``)."""

    step: int
    pending: PendingEvaluation
    model_zip: bytes | None
    waiting: list[Callable[[], None]] = field(default_factory=list)


class BatchedEvalCallback(BaseCallback):
    """SB3's ``EvalCallback`` on the batched evaluator: every ``eval_freq`` calls (gradient steps of the offline
    algorithms) it evaluates ``n_eval_episodes`` episodes and writes ``<log_path>/evaluations.npz`` in
    ``EvalCallback``'s format (``timesteps``, ``results`` and ``ep_lengths`` of shape (n_evals, n_episodes),
    ``successes``), logs ``eval/mean_reward``, ``eval/mean_ep_length``, ``eval/success_rate``.

    Every evaluation plays the same episodes: episode ``i`` is reset with seed ``seed + i`` (EvalCallback's env
    continues its RNG, so each of its evaluations sees other start states). Successive evaluations of the
    learning curve then differ by the policy only.

    :param eval_env: an env or recipe as ``evaluate`` takes, or an ``Evaluator`` (then it is not closed here)
    :param verbose: 1: print each evaluation's results; 2: also a bar of the episodes finished during it
    :param n_envs, max_parallel: as ``evaluate``; the workers start at the first evaluation and stay up until
        the end of training (``on_training_end`` closes an evaluator this callback made)
    :param best_model_save_path: save the model as ``<path>/best_model.zip`` whenever an evaluation beats the
        best mean return so far (``EvalCallback``'s rule)
    :param after_eval: called as ``after_eval(num_timesteps, scores)`` after every evaluation; returning False
        stops training (a hyperparameter search's pruner)
    :param overlap: evaluate beside the training where the evaluator has worker processes that play whole
        episodes (``n_envs > 1``): at an evaluation step the policy's weights (and, for ``best_model.zip``, the
        model zip) are copied, the workers play the episodes with that copy while the gradient steps go on, and the
        result is recorded as soon as every worker has answered, at the latest at the next evaluation or at the end
        of training. The recorded results are those of a synchronous evaluation of the same weights, bit for bit;
        rows of ``progress.csv`` can come after training rows of later steps (each row carries its step).
        Synchronous anyway with ``after_eval`` (its stop must come at the evaluated step), in one process, or for
        a model the workers cannot copy
    """

    def __init__(
        self,
        eval_env: EnvSource | Evaluator,
        n_eval_episodes: int = 5,
        eval_freq: int = 10_000,
        log_path: str | os.PathLike | None = None,
        deterministic: bool = True,
        seed: int | None = 0,
        n_envs: int = 1,
        max_parallel: int | None = None,
        verbose: int = 1,
        best_model_save_path: str | os.PathLike | None = None,
        after_eval: Any = None,
        overlap: bool = True,
    ) -> None:
        super().__init__(verbose=verbose)
        self.after_eval = after_eval
        self.overlap = bool(overlap) and after_eval is None
        self.in_flight: _InFlight | None = None
        self.wait_seconds = 0.0  # the training's time at evaluation steps (and waiting for the last result)
        self.stopped = False
        self.best_model_save_path = None if best_model_save_path is None else os.fspath(best_model_save_path)
        _check_count("n_eval_episodes", n_eval_episodes)
        self.owns_evaluator = not isinstance(eval_env, Evaluator)
        self.evaluator = Evaluator(eval_env, n_envs, max_parallel) if self.owns_evaluator else eval_env
        self.n_eval_episodes = int(n_eval_episodes)
        self.eval_freq = int(eval_freq)
        self.deterministic = deterministic
        self.seed = seed
        self.log_path = None if log_path is None else os.path.join(os.fspath(log_path), "evaluations")
        self.best_mean_reward = -np.inf
        self.last_mean_reward = -np.inf
        self.last_scores: dict[str, Any] | None = None
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[list[float]] = []
        self.evaluations_length: list[list[int]] = []
        self.evaluations_successes: list[list[bool]] = []

    def _init_callback(self) -> None:
        if self.log_path is not None:
            os.makedirs(os.path.dirname(self.log_path), exist_ok=True)

    def _on_step(self) -> bool:
        if self.in_flight is not None and self.in_flight.pending.ready():
            self._collect()
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            start = time.perf_counter()
            try:
                self._collect()  # at the latest here: one evaluation in flight at a time
                if self.overlap and self._submit():
                    return True
                scores = self.evaluate_now()
            finally:
                self.wait_seconds += time.perf_counter() - start
            if self.after_eval is not None and self.after_eval(self.num_timesteps, scores) is False:
                self.stopped = True
                return False
        return True

    def _submit(self) -> bool:
        """Start this step's evaluation in the workers; False if they cannot run it on their own."""
        pending = self.evaluator.submit(self.model, self.n_eval_episodes, self.deterministic, self.seed)
        if pending is None:
            return False
        model_zip = None
        if self.best_model_save_path is not None:  # the model of this step, should its result be the best
            buffer = io.BytesIO()
            self.model.save(buffer)
            model_zip = buffer.getvalue()
        self.in_flight = _InFlight(self.num_timesteps, pending, model_zip)
        return True

    def _collect(self) -> None:
        """Wait for the evaluation in flight (if any), record it, then run what waited for it."""
        flight, self.in_flight = self.in_flight, None
        if flight is None:
            return
        scores = flight.pending.result(progress=self.verbose >= 2)
        self._record(flight.step, scores, flight.model_zip)
        for call in flight.waiting:
            call()

    def then(self, call: Callable[[], None]) -> None:
        """Run ``call`` once every evaluation so far is recorded: now, after waiting for one in flight from an
        earlier step, or (one started at this very step) as soon as its result is recorded. A resume point uses
        this, so that the best evaluation it records is that of a synchronous run."""
        if self.in_flight is not None and self.in_flight.step == self.num_timesteps:
            self.in_flight.waiting.append(call)
            return
        self._collect()
        call()

    def evaluate_now(self) -> dict[str, Any]:
        """One evaluation of the current model: recorded, saved and logged."""
        self._collect()
        scores = self.evaluator.evaluate(
            self.model, self.n_eval_episodes, self.deterministic, self.seed, progress=self.verbose >= 2
        )
        self._record(self.num_timesteps, scores)
        return scores

    def _record(self, step: int, scores: dict[str, Any], model_zip: bytes | None = None) -> None:
        """The evaluation of ``step``: in the arrays, ``evaluations.npz``, the log and ``best_model.zip`` (the
        current model's, or ``model_zip``, that of ``step``)."""
        self.last_scores = scores
        self.evaluations_timesteps.append(step)
        self.evaluations_results.append(scores["episode_returns"])
        self.evaluations_length.append(scores["episode_lengths"])
        self.evaluations_successes.append(scores["episode_successes"])
        if self.log_path is not None:
            with atomic_path(self.log_path + ".npz") as tmp:  # a full disk leaves the last complete file
                np.savez(
                    tmp,
                    timesteps=self.evaluations_timesteps,
                    results=self.evaluations_results,
                    ep_lengths=self.evaluations_length,
                    successes=self.evaluations_successes,
                )
        mean_reward, std_reward = scores["mean_return"], scores["std_return"]
        mean_length, std_length = float(np.mean(scores["episode_lengths"])), float(np.std(scores["episode_lengths"]))
        self.last_mean_reward = mean_reward
        if self.verbose >= 1:
            print(f"Eval num_timesteps={step}, episode_reward={mean_reward:.2f} +/- {std_reward:.2f}")
            print(f"Episode length: {mean_length:.2f} +/- {std_length:.2f}")
            print(f"Success rate: {100 * scores['success_rate']:.2f}%")
        self.logger.record("eval/mean_reward", float(mean_reward))
        self.logger.record("eval/mean_ep_length", mean_length)
        self.logger.record("eval/success_rate", scores["success_rate"])
        self.logger.record("time/total_timesteps", step, exclude="tensorboard")
        self.logger.dump(step)
        if mean_reward > self.best_mean_reward:
            self.best_mean_reward = mean_reward
            if self.best_model_save_path is not None:
                if self.verbose >= 1:
                    print("New best mean reward!")
                path = os.path.join(self.best_model_save_path, "best_model")
                if model_zip is None:
                    self.model.save(path)
                else:
                    with atomic_path(path + ".zip") as tmp:
                        tmp.write_bytes(model_zip)

    def _on_training_end(self) -> None:
        start = time.perf_counter()
        self._collect()
        self.wait_seconds += time.perf_counter() - start
        if self.owns_evaluator:
            self.evaluator.close()
