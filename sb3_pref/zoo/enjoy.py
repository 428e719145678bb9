"""Load a trained run, evaluate it, and record a video where rendering works (rl-baselines3-zoo style).

    python zoo/enjoy.py --algo iql --env box-close -f logs                # the latest run of box-close, 5 episodes
    python zoo/enjoy.py --run logs/iql/box-close_3 --n-episodes 10 --video out.gif
    python zoo/enjoy.py --env box-close -n 1000 --load-best               # 1000 timesteps of best_model.zip
    python zoo/enjoy.py --env box-close --load-checkpoint 20000 --stochastic --no-render

rl-zoo's flags: ``-n`` counts timesteps (the episodes that finish within them are reported), ``--n-episodes``
counts episodes; ``--load-best`` loads ``<run>/best_model.zip``, ``--load-checkpoint N`` loads
``<run>/rl_model_N_steps.zip`` (SB3's ``CheckpointCallback`` names), ``--load-last-checkpoint`` the latest one;
``--stochastic`` samples actions (the default is deterministic, as rl-zoo outside Atari; ``--deterministic`` says so
explicitly); ``--no-render`` skips the video. The env is built as the run trained it (``config.yml``'s
``env_kwargs``), updated with ``--env-kwargs``.

Every env that renders (``render_mode="rgb_array"``: MetaWorld, DMControl, the point env, most gymnasium ids) is
recorded. MuJoCo renders offscreen with ``MUJOCO_GL=osmesa`` (``apt-get install -y libosmesa6``) when no display is
set. Videos are written with imageio: ``.mp4`` needs ``imageio-ffmpeg``; ``.gif`` always works.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_pref import safe_yaml
from sb3_pref.algos import ALGOS as ALGO_CLASSES
from sb3_pref.envs.make import canonical_name, env_suite, make_env
from sb3_pref.evaluation import evaluate
from sb3_pref.pipeline import load_dataset
from sb3_pref.utils import one_line
from sb3_pref.zoo.hyperparams import check_env, load_parts, parse_env_kwargs
from sb3_pref.zoo.run_folder import run_id_pattern

ALGOS = ("iql", "ipl", "dppo")
DEFAULT_EPISODES = 5  # when neither -n nor --n-episodes is given
CHECKPOINT_RE = re.compile(r"^rl_model_(\d+)_steps\.zip$")


def find_run(folder: str | os.PathLike, algo: str, env: str, exp_id: int = 0) -> Path:
    """``<folder>/<algo>/<env>_<id>`` (or ``<env>_<id>_<uuid>``, ``-uuid``); ``exp_id=0`` picks the largest id,
    ``exp_id=-1`` is rl-zoo's "no run folder": ``<folder>/<algo>`` itself."""
    base = Path(folder) / algo
    if exp_id == -1:
        if not base.is_dir():
            raise FileNotFoundError(f"{base} not found (--exp-id -1 reads the run from <folder>/<algo> itself)")
        if not (base / "config.yml").exists():
            raise FileNotFoundError(f"--exp-id -1 reads the run from <folder>/<algo> itself, and {base} has no config.yml")
        return base
    if exp_id < -1:
        raise ValueError(f"--exp-id must be a run id >= 1, 0 (the latest) or -1 (no run folder), got {exp_id}")
    pattern = run_id_pattern(env)
    runs: dict[int, list[Path]] = {}
    for p in base.glob(f"{env}_*") if base.exists() else ():
        if (m := pattern.match(p.name)) and p.is_dir():
            runs.setdefault(int(m.group(1)), []).append(p)
    if not runs:
        raise FileNotFoundError(f"no run of {env!r} under {base}")
    run_id = max(runs) if exp_id == 0 else exp_id
    if run_id not in runs:
        raise FileNotFoundError(f"run {env}_{exp_id} not found under {base}; found ids {sorted(runs)}")
    if len(runs[run_id]) > 1:  # -uuid runs started at the same time can share an id
        names = ", ".join(sorted(p.name for p in runs[run_id]))
        raise FileNotFoundError(f"several runs under {base} have id {run_id} ({names}); give one with --run")
    return runs[run_id][0]


def checkpoints(run: Path) -> dict[int, Path]:
    """The run's ``rl_model_<N>_steps.zip`` files by N."""
    return {int(m.group(1)): p for p in run.glob("rl_model_*_steps.zip") if (m := CHECKPOINT_RE.match(p.name))}


def model_path(
    run: Path, env_name: str, load_best: bool = False, load_checkpoint: int | None = None, load_last: bool = False
) -> Path:
    """The model zip to load: ``<env>.zip`` (the final model), ``best_model.zip`` or ``rl_model_<N>_steps.zip``."""
    if load_best:
        path = run / "best_model.zip"
        if not path.exists():
            raise FileNotFoundError(f"{path} not found (--load-best needs a run trained with evaluations)")
        return path
    if load_checkpoint is not None or load_last:
        found = checkpoints(run)
        if not found:
            raise FileNotFoundError(f"no checkpoint (rl_model_<N>_steps.zip) in {run} (train with --save-freq N)")
        step = max(found) if load_last else load_checkpoint
        if step not in found:
            raise FileNotFoundError(f"{run / f'rl_model_{step}_steps.zip'} not found; checkpoints at steps {sorted(found)}")
        return found[step]
    path = run / f"{env_name}.zip"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found (did the run finish?)")
    return path


def model_tag(path: Path) -> str:
    """``final``, ``best`` or ``step<N>``: which model a result or a video comes from."""
    if path.name == "best_model.zip":
        return "best"
    m = CHECKPOINT_RE.match(path.name)
    return f"step{m.group(1)}" if m else "final"


def run_config(run: Path) -> dict[str, Any]:
    """A zoo run folder's resolved ``config.yml`` (read as plain YAML: no tags, no code)."""
    config_path = Path(run) / "config.yml"
    if not config_path.exists():
        raise FileNotFoundError(f"{run} is not a zoo run folder (no config.yml)")
    config = safe_yaml.load_file(config_path)  # a python/object tag, an alias: refused, one line
    if not isinstance(config, dict) or "env" not in config:
        raise ValueError(f"{config_path}: not a zoo run's config (no 'env' key)")
    return config


# rl-zoo's --custom-objects: the pickled schedules are replaced, not unpickled (they are not needed to act)
CUSTOM_OBJECTS = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}


def load_run(run: Path, device: str = "auto", custom_objects: bool = False, **which: Any) -> tuple[Any, dict[str, Any]]:
    """The trained model and the run's resolved config; ``which``: ``model_path``'s ``load_*`` arguments;
    ``custom_objects``: rl-zoo's ``--custom-objects`` (``CUSTOM_OBJECTS``).

    The config gets ``model_path`` (the zip loaded) added.
    """
    config = run_config(run)
    path = model_path(run, config["env"], **which)
    config["model_path"] = str(path)
    objects = dict(CUSTOM_OBJECTS) if custom_objects else None
    return ALGO_CLASSES[config.get("algo", "iql")].load(path, env=None, device=device, custom_objects=objects), config


def run_env_kwargs(config: dict[str, Any], override: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``make_env`` arguments of a run's env as it trained (``config.yml``'s ``env_kwargs``), updated with
    ``override`` (``--env-kwargs``, as rl-zoo's enjoy updates the run's)."""
    kwargs = config.get("env_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise ValueError(f"config.yml: env_kwargs must be a mapping, got {kwargs!r}")
    return {**kwargs, **(override or {})}


def run_dataset(config: dict[str, Any], trust_pickle: bool = False) -> Any:
    """The offline dataset a run trained on, from its resolved ``config.yml`` (``run_config``): its
    ``dataset`` file, or else the ``data`` section's collection (loaded from the cache, collected if missing)."""
    return load_dataset(config["env"], config.get("dataset"), trust_pickle=trust_pickle, **(config.get("data") or {}))


def run_dataset_key(config: dict[str, Any]) -> tuple[Any, ...]:
    """What ``run_dataset`` depends on in a run's config: runs with equal keys train on the same dataset."""
    return (config["env"], config.get("dataset"), repr(config.get("data")))


def rollout_timesteps(
    model: Any, env: Any, n_timesteps: int, seed: int = 0, deterministic: bool = True, max_episodes: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """rl-zoo's ``-n``: step ``env`` for ``n_timesteps`` (or until ``max_episodes`` episodes end), one episode after
    another, episode ``i`` reset with ``seed + i`` (the same episodes as ``evaluate``).

    Returns ``evaluate``'s keys over the finished episodes (``success_rate`` and the means are None when no episode
    finished), ``n_timesteps`` (the steps taken) and ``unfinished_episode`` (length and return of the episode cut off
    by the step budget, or None). ``progress``: a tqdm bar over the timesteps (rl-zoo's ``-P``).
    """
    bar = None
    if progress:
        try:
            from tqdm import tqdm
        except ImportError as exc:
            raise ValueError("-P needs tqdm: pip install tqdm") from exc
        bar = tqdm(total=n_timesteps, unit="step", file=sys.stderr)
    returns: list[float] = []
    lengths: list[int] = []
    successes: list[bool] = []
    seeds: list[int] = []
    steps = 0
    ep_return, ep_len, ep_success = 0.0, 0, False
    obs, _ = env.reset(seed=seed)
    while steps < n_timesteps and (max_episodes is None or len(returns) < max_episodes):
        action, _ = model.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        if bar is not None:
            bar.update(1)
        ep_return += float(reward)
        ep_len += 1
        ep_success = ep_success or bool(info.get("is_success", False))
        if terminated or truncated:
            returns.append(ep_return)
            lengths.append(ep_len)
            successes.append(ep_success)
            seeds.append(seed + len(seeds))
            ep_return, ep_len, ep_success = 0.0, 0, False
            if steps < n_timesteps and (max_episodes is None or len(returns) < max_episodes):
                obs, _ = env.reset(seed=seed + len(seeds))
    if bar is not None:
        bar.close()
    finished = len(returns) > 0
    return {
        "success_rate": float(np.mean(successes)) if finished else None,
        "mean_return": float(np.mean(returns)) if finished else None,
        "std_return": float(np.std(returns)) if finished else None,
        "episode_returns": returns,
        "episode_lengths": lengths,
        "episode_successes": successes,
        "episode_seeds": seeds,
        "n_timesteps": steps,
        "unfinished_episode": {"length": ep_len, "return": ep_return} if ep_len else None,
    }


def render_kwargs(env_name: str, size: int = 240, camera: str | None = None) -> dict[str, Any]:
    """``make_env`` arguments for ``size``-pixel ``rgb_array`` frames of ``env_name``."""
    kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
    suite = env_suite(env_name)
    if suite == "metaworld":
        kwargs.update(width=size, height=size)
        if camera is not None:
            kwargs["camera_name"] = camera
    elif suite == "dmc":
        kwargs["render_kwargs"] = {"width": size, "height": size}
    elif canonical_name(env_name) == "point-reach":
        kwargs["render_size"] = size
    return kwargs


def record_video(
    model: Any,
    env_name: str,
    path: Path,
    n_episodes: int = 1,
    seed: int = 0,
    fps: int = 30,
    max_frames: int = 500,
    size: int = 240,
    camera: str | None = None,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> Path:
    """Roll out episodes with ``render_mode="rgb_array"`` and write up to ``max_frames`` frames (the first frame of each
    episode is its reset state; the last episode's final state closes the video); ``env_kwargs``: the run's
    ``make_env`` arguments (``run_env_kwargs``)."""
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "osmesa")
    import imageio

    env = make_env(env_name, seed=seed, **{**(env_kwargs or {}), **render_kwargs(env_name, size, camera)})
    # MetaWorld's corner camera renders upside down; its default camera is upright.
    flip = camera == "corner"
    frames: list[np.ndarray] = []

    def grab() -> None:
        frame = env.render()
        if frame is None:
            raise RuntimeError(f"{env_name} returned no frame from render()")
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise RuntimeError(f"{env_name} rendered a frame of shape {frame.shape}, expected (H, W, 3)")
        frames.append(np.ascontiguousarray(frame[::-1] if flip else frame, dtype=np.uint8))

    try:
        for ep in range(n_episodes):
            obs, _ = env.reset(seed=seed + ep)
            grab()
            done = False
            while not done and len(frames) < max_frames:
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                grab()
            if len(frames) >= max_frames:
                break
    finally:
        env.close()
    frames = frames[:max_frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps)
    else:
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    return path


def write_reward_log(folder: str | os.PathLike, env_name: str, scores: dict[str, Any], t_start: float) -> Path:
    """rl-zoo's ``--reward-log DIR``: the episodes in ``DIR/0.monitor.csv``, SB3 ``Monitor``'s format (a JSON
    header line, then ``r,l,t`` per episode) plus ``is_success`` and ``seed``. The episodes run side by side, so
    ``t`` is the time at which the evaluation returned, for every row."""
    from stable_baselines3.common.monitor import ResultsWriter

    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    writer = ResultsWriter(str(path / "0"), header={"t_start": t_start, "env_id": env_name},
                           extra_keys=("is_success", "seed"))  # fmt: skip
    elapsed = round(time.time() - t_start, 6)
    try:
        for r, n, ok, s in zip(scores["episode_returns"], scores["episode_lengths"], scores["episode_successes"],
                               scores["episode_seeds"], strict=True):  # fmt: skip
            writer.write_row({"r": round(float(r), 6), "l": int(n), "t": elapsed, "is_success": bool(ok), "seed": int(s)})
    finally:
        writer.close()
    return path / "0.monitor.csv"


def run(args: argparse.Namespace, prog: str = "zoo/enjoy.py") -> int:
    """Evaluate a run as ``args`` say (``sb3_pref.commands.enjoy``'s flags); errors are one line prefixed ``prog``."""

    def error(message: str) -> int:
        print(f"{prog}: error: {one_line(message)}", file=sys.stderr)
        return 2

    try:
        load_parts(getattr(args, "imports", None))  # --import / --gym-packages
        if args.algo not in ALGOS:
            raise ValueError(f"unknown algo {args.algo!r}; available: {', '.join(ALGOS)}")
        if args.run is None and args.env is None:
            raise ValueError("give --run PATH or --env NAME (with -f and --exp-id)")
        for flag, value in (("-n", args.n_timesteps), ("--n-episodes", args.n_episodes)):
            if value is not None and value < 1:
                raise ValueError(f"{flag} must be >= 1, got {value}")
        if args.num_threads == 0 or args.num_threads < -1:
            raise ValueError(f"--num-threads must be a positive integer or -1 (torch's default), got {args.num_threads}")
        if args.stochastic and args.deterministic:
            raise ValueError("--stochastic and --deterministic contradict each other (deterministic is the default)")
        override = parse_env_kwargs(args.env_kwargs)
        run = Path(args.run) if args.run is not None else find_run(args.folder, args.algo, args.env, args.exp_id)
        if args.num_threads > 0:
            torch.set_num_threads(args.num_threads)
        which = {"load_best": args.load_best, "load_checkpoint": args.load_checkpoint, "load_last": args.load_last_checkpoint}
        model, config = load_run(run, args.device, custom_objects=args.custom_objects, **which)
        env_name = config["env"]
        env_kwargs = run_env_kwargs(config, override)
        check_env(env_name, env_kwargs)  # a bad --env-kwargs: one line naming it
    except (ValueError, FileNotFoundError) as exc:
        return error(str(exc))
    if args.verbose:
        print(f"Loading {config['model_path']}", file=sys.stderr)
    deterministic = not args.stochastic
    env = make_env(env_name, seed=args.seed, **env_kwargs)
    t_start = time.time()
    try:  # the same episodes as the video: episode i is reset with seed + i
        if args.n_timesteps is not None:
            scores = rollout_timesteps(
                model, env, args.n_timesteps, args.seed, deterministic, args.n_episodes, progress=args.progress
            )
            if not scores["episode_returns"]:
                print(f"no episode finished within -n {args.n_timesteps} timesteps", file=sys.stderr)
        else:
            n_episodes = DEFAULT_EPISODES if args.n_episodes is None else args.n_episodes
            scores = evaluate(
                model, env, n_episodes=n_episodes, deterministic=deterministic, seed=args.seed, n_envs=args.n_envs,
                progress=args.progress,
            )  # fmt: skip
    except ValueError as exc:  # a bad --n-envs
        return error(str(exc))
    finally:
        env.close()
    scores = {k: (float(v) if isinstance(v, (float, np.floating, int, np.integer)) else v) for k, v in scores.items()}
    if "n_timesteps" in scores:
        scores["n_timesteps"] = int(scores["n_timesteps"])
    tag = model_tag(Path(config["model_path"]))
    header = {"run": str(run), "env": env_name, "model": tag, "model_path": config["model_path"]}
    header["deterministic"] = deterministic
    header["env_kwargs"] = env_kwargs
    print(json.dumps({**header, **scores}, indent=2, default=str))
    if args.reward_log:
        print(f"reward log: {write_reward_log(args.reward_log, env_name, scores, t_start)}", file=sys.stderr)
    if not args.no_render:
        default_name = f"{env_name}.gif" if tag == "final" else f"{env_name}-{tag}.gif"
        path = Path(args.video) if args.video else run / "videos" / default_name
        try:
            record_video(
                model, env_name, path, args.video_episodes, args.seed, args.fps, args.max_frames, args.size, args.camera,
                deterministic, env_kwargs,
            )  # fmt: skip
            print(f"video: {path}")
        except Exception as exc:  # rendering depends on the machine (GL, codecs) and the env
            print(f"no video: rendering {env_name} failed ({type(exc).__name__}: {exc})", file=sys.stderr)
    return 0
