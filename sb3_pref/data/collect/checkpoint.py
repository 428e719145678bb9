"""Checkpoints of a SAC collection (source ``sac`` with ``checkpoint_every``), so that a killed collection continues
where it stopped and ends with the bytes of an uninterrupted one.

A checkpoint is taken at an episode boundary (after SB3's VecEnv has reset the env for the next episode) and holds
SAC's weights and optimizer states (``torch.save`` of tensors, loaded with ``weights_only=True``), its replay buffer
and the recorded episodes (``.npz``), and in ``state.json`` every counter and RNG state the rest of the run reads:
NumPy's global RNG (the replay buffer's sampling), Python's ``random``, torch's CPU generator, the spaces' RNGs and
the env's RNG as it was *before* the reset that began the current episode. Resuming rebuilds the model from the
same arguments and seed, loads all of that, and replays that reset from the saved RNG state, which must give the
saved observation (checked), since a MuJoCo reset depends only on the RNG.

The folder holds ``ckpt_<step>/`` and ``latest.json`` (written last, atomically; it names the checkpoint, the
collection's settings and each file's SHA-256): a kill while a checkpoint is written leaves the previous one.
No pickle is read back.
"""

from __future__ import annotations

import json
import random
import shutil
from collections import deque
from itertools import pairwise
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_pref.utils import DataError, atomic_path, file_sha256

LATEST = "latest.json"
VERSION = 1
_EPISODE_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")
_BUFFER_KEYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class ResetRNG(gym.Wrapper):
    """Remember the env's RNG state before each reset: the state a resumed run replays the current episode's reset
    from. Draws nothing."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.before_reset: dict[str, Any] | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        rng = getattr(self.env.unwrapped, "_np_random", None)
        self.before_reset = None if rng is None else _generator_state(rng)
        return self.env.reset(**kwargs)


def _generator_state(rng: np.random.Generator) -> dict[str, Any]:
    return json.loads(json.dumps(rng.bit_generator.state))


def _set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state


def _spaces(model: Any, env: gym.Env) -> list[gym.Space]:
    """The spaces whose RNGs a run may draw from (SB3 samples warm-up actions from ``model.action_space``)."""
    base = env.unwrapped
    found: list[gym.Space] = []
    for space in (model.action_space, model.observation_space, base.action_space, base.observation_space,
                  getattr(base, "goal_space", None)):  # fmt: skip
        if isinstance(space, gym.Space) and not any(space is s for s in found):
            found.append(space)
    return found


def _stack_episodes(episodes: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    out = {"episode_lengths": np.array([len(ep["rewards"]) for ep in episodes], dtype=np.int64)}
    for key in _EPISODE_KEYS:
        parts = [np.asarray(ep[key]) for ep in episodes]
        out[f"ep_{key}"] = np.concatenate(parts) if parts else np.zeros(0)
    return out


def _split_episodes(arrays: Any) -> list[dict[str, np.ndarray]]:
    lengths = arrays["episode_lengths"]
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    columns = {key: arrays[f"ep_{key}"] for key in _EPISODE_KEYS}
    return [{key: columns[key][a:b] for key in _EPISODE_KEYS} for a, b in pairwise(bounds)]


def save(folder: Path, settings: dict[str, Any], model: Any, recorder: Any, reset_rng: ResetRNG, physics: Any,
         seconds: float | None = None) -> Path:
    """Write a checkpoint of ``model`` (at an episode boundary) under ``folder``; returns its directory. ``seconds``:
    the collection's wall time so far, over every process that worked on it (None: not known)."""
    import torch

    if recorder.episodes and recorder.episodes[-1]["rewards"]:
        raise DataError("a checkpoint needs an episode boundary; checkpoint_every must be a multiple of the episode "
                        "length", field="checkpoint_every")  # fmt: skip
    step = int(model.num_timesteps)
    tmp = folder / f"ckpt_{step}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    ent = getattr(model, "log_ent_coef", None)
    torch.save({"params": model.get_parameters(), "log_ent_coef": None if ent is None else ent.detach().clone(),
                "torch_rng": torch.get_rng_state()}, tmp / "weights.pt")  # fmt: skip
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    arrays = {f"rb_{k}": getattr(buf, k)[:n] for k in _BUFFER_KEYS}
    arrays.update(_stack_episodes(recorder.episodes[:-1]))
    arrays["last_obs"] = np.asarray(model._last_obs)
    arrays["last_episode_starts"] = np.asarray(model._last_episode_starts)
    if physics is not None:
        done = [np.stack(ep) for ep in physics.episodes[:-1]]
        arrays["physics_lengths"] = np.array([len(s) for s in done], dtype=np.int64)
        arrays["physics_states"] = np.concatenate(done) if done else np.zeros(0)
    np.savez(tmp / "arrays.npz", **arrays)
    legacy = np.random.get_state()
    state = {
        "version": VERSION, "step": step, "settings": settings, "seconds": seconds,
        "counters": {"num_timesteps": step, "_n_updates": int(model._n_updates), "_episode_num": int(model._episode_num),
                     "_current_progress_remaining": float(model._current_progress_remaining),
                     "buffer_pos": int(buf.pos), "buffer_full": bool(buf.full)},
        "ep_info_buffer": [dict(e) for e in (model.ep_info_buffer or [])],
        "ep_success_buffer": list(model.ep_success_buffer or []),
        "rng": {
            "numpy": [legacy[0], legacy[1].tolist(), int(legacy[2]), int(legacy[3]), float(legacy[4])],
            "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
            "env_before_reset": reset_rng.before_reset,
            "spaces": [None if s._np_random is None else _generator_state(s._np_random) for s in _spaces(model, reset_rng)],
        },
    }  # fmt: skip
    (tmp / "state.json").write_text(json.dumps(state, default=float) + "\n")
    final = publish(folder, tmp, step, settings)
    for old in folder.glob("ckpt_*"):
        if old != final and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    return final


def publish(folder: Path, tmp: Path, step: int, settings: dict[str, Any]) -> Path:
    """Rename the written checkpoint ``tmp`` to ``folder/ckpt_<step>`` and point ``latest.json`` at it (written
    last, atomically, with each file's SHA-256); returns the checkpoint's directory."""
    final = folder / f"ckpt_{step}"
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    files = {p.name: file_sha256(p) for p in sorted(final.iterdir())}
    with atomic_path(folder / LATEST) as out:
        out.write_text(json.dumps({"checkpoint": final.name, "step": step, "settings": settings, "files": files},
                                  indent=1) + "\n")  # fmt: skip
    return final


def read_pointer(folder: Path) -> dict[str, Any] | None:
    """``latest.json`` of ``folder`` (None when there is none), with ``path``: the checkpoint folder it names."""
    pointer = folder / LATEST
    if not pointer.is_file():
        return None
    try:
        info = json.loads(pointer.read_text())
        return {**info, "path": folder / str(info["checkpoint"]), "step": int(info["step"]),
                "files": dict(info["files"]), "settings": info["settings"]}  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"unreadable checkpoint pointer ({exc})", pointer) from exc


# Settings that only say when SAC stops: the steps before the stop do not depend on them, so a run may resume
# under others (a new stop that lies behind the checkpoint stops the run at its next episode end)
STOP_SETTINGS = ("until_success", "success_window", "success_min_steps")


def latest(folder: Path, settings: dict[str, Any]) -> Path | None:
    """The checkpoint ``latest.json`` names, after checking its files and that it is of this collection (the same
    settings but for ``STOP_SETTINGS``); None when the folder holds none."""
    info = read_pointer(folder)
    if info is None:
        return None
    ckpt, files = info["path"], info["files"]
    saved = {k: v for k, v in info["settings"].items() if k not in STOP_SETTINGS}
    wanted = {k: v for k, v in json.loads(json.dumps(settings, default=str)).items() if k not in STOP_SETTINGS}
    if "arithmetic" not in saved:  # a checkpoint from before the code paths were recorded
        wanted.pop("arithmetic", None)
    if wanted != saved:
        diff = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
        raise DataError(f"the checkpoint is of another collection (differs in {', '.join(diff)}); remove the folder "
                        "or pass its own settings", folder, "checkpoint_dir")  # fmt: skip
    for name, digest in files.items():
        path = ckpt / name
        if not path.is_file() or file_sha256(path) != digest:
            raise DataError(f"checkpoint file {name} is missing or changed (SHA-256 mismatch)", ckpt, "checkpoint_dir")
    return ckpt


def peek(folder: Path) -> tuple[int, list[dict[str, np.ndarray]], float | None]:
    """A collection's state at its latest checkpoint, read without resuming it: the step, the finished episodes
    and SAC's entropy coefficient (None for a fixed one)."""
    import torch

    info = read_pointer(folder)
    if info is None:
        raise DataError(f"no checkpoint ({LATEST} missing)", folder, "checkpoint_dir")
    ckpt, step = info["path"], info["step"]
    try:
        with np.load(ckpt / "arrays.npz") as npz:
            episodes = _split_episodes({k: npz[k] for k in npz.files if k == "episode_lengths" or k.startswith("ep_")})
        ent = torch.load(ckpt / "weights.pt", weights_only=True)["log_ent_coef"]
    except (OSError, ValueError, KeyError) as exc:  # a checkpoint replaced while it was read: read it again
        raise DataError(f"unreadable checkpoint ({exc}); the collection may have just replaced it, try again", ckpt) from exc
    return step, episodes, None if ent is None else float(ent.exp())


def restore(ckpt: Path, model: Any, recorder: Any, vec_env: Any, reset_rng: ResetRNG, physics: Any) -> None:
    """Load checkpoint ``ckpt`` into a freshly built ``model`` (same arguments and seed) and replay the current
    episode's reset; afterwards ``model.learn(..., reset_num_timesteps=False)`` continues the run."""
    import torch

    state = json.loads((ckpt / "state.json").read_text())
    weights = torch.load(ckpt / "weights.pt", weights_only=True)
    model.set_parameters(weights["params"], exact_match=True)
    if weights["log_ent_coef"] is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(weights["log_ent_coef"])
    c = state["counters"]
    model.num_timesteps, model._n_updates, model._episode_num = c["num_timesteps"], c["_n_updates"], c["_episode_num"]
    model._current_progress_remaining = c["_current_progress_remaining"]
    if model.num_timesteps > model.learning_starts and hasattr(model, "bind_fused_layout"):
        model.bind_fused_layout()  # the uninterrupted run has trained, so it acts through the fused layout
    with np.load(ckpt / "arrays.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    buf = model.replay_buffer
    n = len(arrays["rb_rewards"])
    for key in _BUFFER_KEYS:
        getattr(buf, key)[:n] = arrays[f"rb_{key}"]
    buf.pos, buf.full = c["buffer_pos"], c["buffer_full"]
    recorder.episodes = [{k: list(v) for k, v in ep.items()} for ep in _split_episodes(arrays)]  # as recorded: lists
    if physics is not None:
        bounds = np.concatenate([[0], np.cumsum(arrays["physics_lengths"])])
        physics.episodes = [list(arrays["physics_states"][a:b]) for a, b in pairwise(bounds)]
    model.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(state["ep_success_buffer"], maxlen=model._stats_window_size)
    # the current episode's reset, replayed from the env RNG's state before it
    rng = state["rng"]
    if rng["env_before_reset"] is not None:
        base = reset_rng.env.unwrapped
        if getattr(base, "_np_random", None) is None:
            base._np_random = np.random.default_rng()
        _set_generator_state(base._np_random, rng["env_before_reset"])
    layer: Any = reset_rng
    while isinstance(layer, gym.Wrapper):  # make_env's SeedOnFirstReset: its seed went to the run's first reset
        if hasattr(layer, "_pending_seed"):
            layer._pending_seed = None
        layer = layer.env
    obs, _ = vec_env.envs[0].reset()
    if not np.array_equal(np.asarray(obs).reshape(arrays["last_obs"].shape), arrays["last_obs"]):
        raise DataError("replaying the episode's reset does not give the saved observation: this env's reset depends "
                        "on more than its RNG, so it cannot be resumed", ckpt, "checkpoint_dir")  # fmt: skip
    model._last_obs = arrays["last_obs"]
    model._last_episode_starts = arrays["last_episode_starts"]
    # every RNG last: building the model and the reset above drew from some of them
    for space, saved in zip(_spaces(model, reset_rng), rng["spaces"], strict=True):
        if saved is not None:
            if space._np_random is None:
                space.seed(0)
            _set_generator_state(space._np_random, saved)
    np.random.set_state((rng["numpy"][0], np.array(rng["numpy"][1], dtype=np.uint32), *rng["numpy"][2:]))
    random.setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
    torch.set_rng_state(weights["torch_rng"])


def seconds_before(folder: Path) -> float | None:
    """The wall time a collection resuming from ``folder`` has behind it: 0.0 without a checkpoint, the latest
    checkpoint's recorded time, or None when that checkpoint did not record it."""
    info = read_pointer(folder)
    if info is None:
        return 0.0
    try:
        value = json.loads((info["path"] / "state.json").read_text()).get("seconds")  # absent: written before it was kept
    except (OSError, ValueError) as exc:
        raise DataError(f"unreadable checkpoint ({exc})", info["path"], "checkpoint_dir") from exc
    return None if value is None else float(value)
