"""Env copies and the worker processes that step them: episode seeds, env recipes, the commands a worker runs
(reset or step) and the model it receives. Imports neither torch nor Stable-Baselines3, so workers start quickly."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

START_METHODS = ("spawn", "forkserver")
WORKER_MODES = ("episodes", "steps")

# Seconds between two progress lines when stderr is not a terminal (as sb3_pref.reward._common.epoch_bar).
PROGRESS_INTERVAL_S = 15.0

EnvSource = gym.Env | Callable[[], gym.Env]


# ---------------------------------------------------------------------------------------------- seeds and copies
def episode_seeds(n_episodes: int, seed: int | None) -> list[int]:
    """The reset seed of each episode: ``seed + i``, or fresh entropy per episode when ``seed`` is None."""
    if seed is None:
        return [int(s) for s in np.random.SeedSequence().generate_state(n_episodes, dtype=np.uint32)]
    return [int(seed) + i for i in range(n_episodes)]


def env_recipe(env: EnvSource) -> Callable[[], gym.Env] | None:
    """A zero-argument callable that makes copies of ``env``, or None if ``env`` cannot be copied.

    ``make_env`` envs carry their recipe (``env.make_env_recipe``); a ``LearnedRewardWrapper`` around a copyable
    env gives one through ``copy_recipe``; a callable is its own recipe. Any other env (another wrapper, an env made
    by hand) is not copyable.
    """
    if isinstance(env, gym.Env):
        recipe = env.__dict__.get("make_env_recipe")  # set on the env make_env returns, not inherited by wrappers
        if recipe is not None:
            return recipe
        wrappers = sys.modules.get("sb3_pref.envs.wrappers")  # not imported: env cannot be a LearnedRewardWrapper
        if wrappers is not None and type(env) is wrappers.LearnedRewardWrapper:
            inner = env_recipe(env.env)
            return None if inner is None else env.copy_recipe(inner)
        return None
    if callable(env):
        return env
    raise TypeError(f"env must be a gymnasium env or a zero-argument callable returning one, got {type(env).__name__}")


def _check_count(name: str, value: Any, allow_none: bool = False) -> None:
    if allow_none and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 1{' or None' if allow_none else ''}, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value!r}")


def _is_vec_env(env: Any) -> bool:
    vec = sys.modules.get("stable_baselines3.common.vec_env")
    return vec is not None and isinstance(env, vec.VecEnv)


class _NoBar:
    """What ``_progress_bar`` returns when no bar is wanted: tqdm is not even imported."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(n_episodes: int, enabled: bool) -> Any:
    """Episodes finished out of ``n_episodes`` on stderr: a tqdm bar on a terminal, else a line every
    ``PROGRESS_INTERVAL_S`` seconds and one at the end."""
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    tty = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=n_episodes, desc="evaluate", unit="ep", leave=not tty,
                mininterval=0.5 if tty else PROGRESS_INTERVAL_S, dynamic_ncols=tty)  # fmt: skip


# ---------------------------------------------------------------------------------------------- stepping
# A command is (env index, seed, action): action None resets with seed, otherwise the env steps.
# A result is (obs, is_success, reward, done, gt_reward); reward and gt_reward are None after a reset, gt_reward also
# when the env reports no info["gt_reward"].
Command = tuple[int, "int | None", "np.ndarray | None"]
Result = tuple[np.ndarray, bool, "float | None", bool, "float | None"]


def _run_commands(envs: list[gym.Env], commands: list[Command]) -> list[Result]:
    out: list[Result] = []
    for index, seed, action in commands:
        env = envs[index]
        if action is None:
            obs, info = env.reset(seed=seed)
            out.append((obs, bool(info.get("is_success", False)), None, False, None))
        else:
            obs, reward, terminated, truncated, info = env.step(action)
            gt = info.get("gt_reward")
            success = bool(info.get("is_success", False))
            out.append((obs, success, float(reward), bool(terminated or truncated), None if gt is None else float(gt)))
    return out


def _model_payload(model: Any) -> tuple[str, bytes] | None:
    """``model`` as bytes a worker can rebuild it from, or None if it cannot be copied exactly.

    An SB3 algorithm whose ``predict`` is SB3's (``policy.predict``) travels as its policy, a torch module by
    ``torch.save`` (which writes storages shared by several parameters, as IQL's fused layout has, once, and keeps
    that layout, so the copy's actions equal the original's bit for bit); a torch module likewise. Both must be on
    the CPU (a copy on another device would compute other bits). Any other model is cloudpickled.
    """
    torch = sys.modules.get("torch")
    base = sys.modules.get("stable_baselines3.common.base_class")
    if base is not None and isinstance(model, base.BaseAlgorithm):
        offline = sys.modules.get("sb3_pref.algos.common")
        standard = {base.BaseAlgorithm.predict, *([offline.OfflineAlgorithm.predict] if offline else [])}
        if type(model).predict not in standard:
            return None
        model = model.policy
    import cloudpickle

    try:
        if torch is not None and isinstance(model, torch.nn.Module):
            if any(t.device.type != "cpu" for t in [*model.parameters(), *model.buffers()]):
                return None
            import io

            buffer = io.BytesIO()
            torch.save(model, buffer, pickle_module=cloudpickle)  # cloudpickle: a lambda among its attributes is fine
            return "torch", buffer.getvalue()
        return "cloudpickle", cloudpickle.dumps(model)
    except Exception:  # a lock, an open file, a generator...: the workers step, this process predicts
        return None


def _load_model(kind: str, data: bytes) -> Any:
    """The worker's side of ``_model_payload``. The bytes come from the process that started this worker (its
    own model, through a pipe), never from a file or a user, so unpickling them in full is safe."""
    if kind == "torch":
        import io

        import torch

        return torch.load(io.BytesIO(data), weights_only=False)
    import cloudpickle

    return cloudpickle.loads(data)


class _Worker:
    """A worker process (``main(conn, payload)``, the evaluator's ``_worker_main``) and the pipe to it."""

    def __init__(self, ctx: Any, payload: bytes, index: int, main: Callable[[Any, bytes], None]):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=main, args=(child, payload), daemon=True, name=f"sb3-pref-eval-{index}")
        self.process.start()
        child.close()
        self.n_envs = 0
        self._started = False

    def send(self, cmd: str, arg: Any = None) -> None:
        try:
            self.conn.send((cmd, arg))
        except OSError:  # a message larger than the pipe's buffer meets a worker that has gone: say why it went
            self.recv()  # raises the worker's own error, or that it died
            raise self._died() from None

    def _died(self) -> RuntimeError:
        self.process.join(1)
        return RuntimeError(
            f"evaluation worker {self.process.name} died (exit code {self.process.exitcode}); with the 'spawn' start "
            "method the main script must guard its code with `if __name__ == '__main__':`"
        )

    def recv(self) -> Any:
        if not self._started:  # the start-up message comes before the first answer
            self._started = True
            self._receive()
        return self._receive()

    def ready(self) -> bool:
        """Whether an answer is waiting (``recv`` will not block); a death counts as one (``recv`` reports it)."""
        if not self._started and self.conn.poll():
            self._started = True
            self._receive()
        return self._started and self.conn.poll()

    def _receive(self) -> Any:
        try:
            status, value = self.conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if status == "error":
            raise RuntimeError(f"evaluation worker {self.process.name} failed:\n{value}")
        return value

    def close(self) -> None:
        try:
            if self.process.is_alive():
                self.send("close")
                if self.conn.poll(10):
                    self.conn.recv()
        except (OSError, EOFError, RuntimeError):
            pass
        self.process.join(5)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5)
        self.conn.close()


