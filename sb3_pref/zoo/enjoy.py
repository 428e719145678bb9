"""Load a trained run, evaluate it, and record a video where rendering works (rl-baselines3-zoo style).

    python zoo/enjoy.py --algo iql --env box-close -f logs                # the latest run of box-close, 5 episodes
    python zoo/enjoy.py --run logs/iql/box-close_3 --n-episodes 10 --video out.gif
    python zoo/enjoy.py --env box-close -n 1000 --load-best               # 1000 timesteps of best_model.zip
    python zoo/enjoy.py --env box-close --load-checkpoint 20000 --stochastic --no-render

rl-zoo's flags: ``-n`` counts timesteps (the episodes that finish within them are reported), ``--n-episodes``
counts episodes; ``--load-best`` loads ``<run>/best_model.zip``, ``--load-checkpoint N`` loads
``<run>/rl_model_N_steps.zip`` (SB3's ``CheckpointCallback`` names), ``--load-last-checkpoint`` the latest one;
``--stochastic`` samples actions (the default is deterministic); ``--no-render`` skips the video.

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
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref import safe_yaml
from sb3_pref.algos import ALGOS as ALGO_CLASSES
from sb3_pref.envs.make import canonical_name, env_suite, make_env
from sb3_pref.evaluation import evaluate
from sb3_pref.pipeline import load_dataset
from sb3_pref.utils import one_line

ALGOS = ("iql", "ipl", "dppo")
DEFAULT_EPISODES = 5  # when neither -n nor --n-episodes is given
CHECKPOINT_RE = re.compile(r"^rl_model_(\d+)_steps\.zip$")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zoo/enjoy.py", description="Evaluate a trained run and record a video.")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags (``sb3-pref enjoy`` and ``zoo/enjoy.py``)."""
    p.add_argument("--algo", type=str, default="iql")
    p.add_argument("--env", type=str, default=None, help="env of the run (with -f and --exp-id)")
    p.add_argument("-f", "--folder", type=str, default="logs", help="log folder")
    p.add_argument("--exp-id", type=int, default=0, help="run id (0: the latest)")
    p.add_argument("--run", type=str, default=None, help="a run folder (instead of --env/-f/--exp-id)")
    p.add_argument(
        "-n", "--n-timesteps", type=int, default=None,
        help="evaluate for this many timesteps, one episode after another (as rl-zoo); the finished episodes are reported",
    )  # fmt: skip
    p.add_argument(
        "--n-episodes", type=int, default=None,
        help=f"evaluate this many episodes (default {DEFAULT_EPISODES} without -n; with -n: stop at whichever comes first)",
    )  # fmt: skip
    which = p.add_mutually_exclusive_group()
    which.add_argument("--load-best", action="store_true", help="load best_model.zip of the run (the best evaluation)")
    which.add_argument(
        "--load-checkpoint", type=int, default=None, metavar="N", help="load the checkpoint rl_model_N_steps.zip of the run"
    )
    which.add_argument("--load-last-checkpoint", action="store_true", help="load the run's latest rl_model_N_steps.zip")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (evaluation and video)")
    p.add_argument(
        "--n-envs", type=int, default=1,
        help="evaluation worker processes for --n-episodes (1: in this process); the episodes run side by side either way",
    )  # fmt: skip
    p.add_argument(
        "--video", type=str, default=None, help="video path (.gif or .mp4); default <run>/videos/<env>[-<model>].gif"
    )
    p.add_argument("--video-episodes", type=int, default=1, help="episodes recorded in the video")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument(
        "--max-frames", type=int, default=500, help="at most this many frames (rendering costs ~0.25 s/frame on CPU)"
    )
    p.add_argument("--size", type=int, default=240, help="frame width and height (MetaWorld, DMControl, the point env)")
    p.add_argument("--camera", type=str, default=None, help="MetaWorld camera name (default: the env's; 'corner' is flipped)")
    p.add_argument("--no-render", action="store_true", help="evaluate only, no video")
    p.add_argument("--device", type=str, default="auto")


def find_run(folder: str | os.PathLike, algo: str, env: str, exp_id: int = 0) -> Path:
    """``<folder>/<algo>/<env>_<id>``; ``exp_id=0`` picks the largest id."""
    base = Path(folder) / algo
    pattern = re.compile(rf"^{re.escape(env)}_(\d+)$")
    runs = {int(m.group(1)): p for p in base.glob(f"{env}_*") if (m := pattern.match(p.name))} if base.exists() else {}
    if not runs:
        raise FileNotFoundError(f"no run of {env!r} under {base}")
    if exp_id == 0:
        return runs[max(runs)]
    if exp_id not in runs:
        raise FileNotFoundError(f"run {env}_{exp_id} not found under {base}; found ids {sorted(runs)}")
    return runs[exp_id]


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


def load_run(run: Path, device: str = "auto", **which: Any) -> tuple[Any, dict[str, Any]]:
    """The trained model and the run's resolved config; ``which``: ``model_path``'s ``load_*`` arguments.

    The config gets ``model_path`` (the zip loaded) added.
    """
    config = run_config(run)
    path = model_path(run, config["env"], **which)
    config["model_path"] = str(path)
    return ALGO_CLASSES[config.get("algo", "iql")].load(path, env=None, device=device), config


def run_dataset(config: dict[str, Any], trust_pickle: bool = False) -> Any:
    """The offline dataset a run trained on, from its resolved ``config.yml`` (``run_config``): its
    ``dataset`` file, or else the ``data`` section's collection (loaded from the cache, collected if missing)."""
    return load_dataset(config["env"], config.get("dataset"), trust_pickle=trust_pickle, **(config.get("data") or {}))


def run_dataset_key(config: dict[str, Any]) -> tuple[Any, ...]:
    """What ``run_dataset`` depends on in a run's config: runs with equal keys train on the same dataset."""
    return (config["env"], config.get("dataset"), repr(config.get("data")))


def rollout_timesteps(
    model: Any, env: Any, n_timesteps: int, seed: int = 0, deterministic: bool = True, max_episodes: int | None = None
) -> dict[str, Any]:
    """rl-zoo's ``-n``: step ``env`` for ``n_timesteps`` (or until ``max_episodes`` episodes end), one episode after
    another, episode ``i`` reset with ``seed + i`` (the same episodes as ``evaluate``).

    Returns ``evaluate``'s keys over the finished episodes (``success_rate`` and the means are None when no episode
    finished), ``n_timesteps`` (the steps taken) and ``unfinished_episode`` (length and return of the episode cut off
    by the step budget, or None).
    """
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
) -> Path:
    """Roll out episodes with ``render_mode="rgb_array"`` and write up to ``max_frames`` frames (the first frame of each
    episode is its reset state; the last episode's final state closes the video)."""
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "osmesa")
    import imageio

    env = make_env(env_name, seed=seed, **render_kwargs(env_name, size, camera))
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


def _error(message: str) -> int:
    print(f"zoo/enjoy.py: error: {one_line(message)}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    try:
        if args.algo not in ALGOS:
            raise ValueError(f"unknown algo {args.algo!r}; available: {', '.join(ALGOS)}")
        if args.run is None and args.env is None:
            raise ValueError("give --run PATH or --env NAME (with -f and --exp-id)")
        for flag, value in (("-n", args.n_timesteps), ("--n-episodes", args.n_episodes)):
            if value is not None and value < 1:
                raise ValueError(f"{flag} must be >= 1, got {value}")
        run = Path(args.run) if args.run is not None else find_run(args.folder, args.algo, args.env, args.exp_id)
        which = {"load_best": args.load_best, "load_checkpoint": args.load_checkpoint, "load_last": args.load_last_checkpoint}
        model, config = load_run(run, args.device, **which)
    except (ValueError, FileNotFoundError) as exc:
        return _error(str(exc))
    env_name = config["env"]
    deterministic = not args.stochastic
    env = make_env(env_name, seed=args.seed)
    try:  # the same episodes as the video: episode i is reset with seed + i
        if args.n_timesteps is not None:
            scores = rollout_timesteps(model, env, args.n_timesteps, args.seed, deterministic, args.n_episodes)
            if not scores["episode_returns"]:
                print(f"no episode finished within -n {args.n_timesteps} timesteps", file=sys.stderr)
        else:
            n_episodes = DEFAULT_EPISODES if args.n_episodes is None else args.n_episodes
            scores = evaluate(
                model, env, n_episodes=n_episodes, deterministic=deterministic, seed=args.seed, n_envs=args.n_envs
            )
    except ValueError as exc:  # a bad --n-envs
        return _error(str(exc))
    finally:
        env.close()
    scores = {k: (float(v) if isinstance(v, (float, np.floating, int, np.integer)) else v) for k, v in scores.items()}
    if "n_timesteps" in scores:
        scores["n_timesteps"] = int(scores["n_timesteps"])
    tag = model_tag(Path(config["model_path"]))
    header = {"run": str(run), "env": env_name, "model": tag, "model_path": config["model_path"]}
    header["deterministic"] = deterministic
    print(json.dumps({**header, **scores}, indent=2, default=str))
    if not args.no_render:
        default_name = f"{env_name}.gif" if tag == "final" else f"{env_name}-{tag}.gif"
        path = Path(args.video) if args.video else run / "videos" / default_name
        try:
            record_video(
                model, env_name, path, args.video_episodes, args.seed, args.fps, args.max_frames, args.size, args.camera,
                deterministic,
            )  # fmt: skip
            print(f"video: {path}")
        except Exception as exc:  # rendering depends on the machine (GL, codecs) and the env
            print(f"no video: rendering {env_name} failed ({type(exc).__name__}: {exc})", file=sys.stderr)
    return 0
