"""Load a trained run, evaluate it, and record a video where rendering works (rl-baselines3-zoo style).

    python zoo/enjoy.py --algo iql --env box-close -f logs            # the latest run of box-close
    python zoo/enjoy.py --run logs/iql/box-close_3 -n 10 --video out.gif

MuJoCo renders offscreen with ``MUJOCO_GL=osmesa`` (``apt-get install -y libosmesa6``) when no display is set.
Videos are written with imageio: ``.mp4`` needs ``imageio-ffmpeg``; ``.gif`` always works.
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

ALGOS = ("iql", "ipl", "dppo")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zoo/enjoy.py", description="Evaluate a trained run and record a video.")
    p.add_argument("--algo", type=str, default="iql")
    p.add_argument("--env", type=str, default=None, help="env of the run (with -f and --exp-id)")
    p.add_argument("-f", "--folder", type=str, default="logs", help="log folder")
    p.add_argument("--exp-id", type=int, default=0, help="run id (0: the latest)")
    p.add_argument("--run", type=str, default=None, help="a run folder (instead of --env/-f/--exp-id)")
    p.add_argument("-n", "--n-episodes", type=int, default=5, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (evaluation and video)")
    p.add_argument(
        "--n-envs", type=int, default=1,
        help="evaluation worker processes (1: in this process); the episodes run side by side either way",
    )  # fmt: skip
    p.add_argument("--video", type=str, default=None, help="video path (.gif or .mp4); default <run>/videos/<env>.gif")
    p.add_argument("--video-episodes", type=int, default=1, help="episodes recorded in the video")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument(
        "--max-frames", type=int, default=500, help="at most this many frames (rendering costs ~0.25 s/frame on CPU)"
    )
    p.add_argument("--size", type=int, default=240, help="frame width and height (MetaWorld)")
    p.add_argument("--camera", type=str, default=None, help="MetaWorld camera name (default: the env's; 'corner' is flipped)")
    p.add_argument("--no-render", action="store_true", help="evaluate only, no video")
    p.add_argument("--device", type=str, default="auto")
    return p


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


def load_run(run: Path, device: str = "auto") -> tuple[Any, dict[str, Any]]:
    """The trained model and the run's resolved config."""
    import yaml

    from sb3_pref.zoo_cli import algo_class

    config_path = run / "config.yml"
    if not config_path.exists():
        raise FileNotFoundError(f"{run} is not a zoo run folder (no config.yml)")
    config = yaml.safe_load(config_path.read_text())
    model_path = run / f"{config['env']}.zip"
    if not model_path.exists():
        raise FileNotFoundError(f"{model_path} not found (did the run finish?)")
    return algo_class(config.get("algo", "iql")).load(model_path, env=None, device=device), config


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
) -> Path:
    """Roll out deterministic episodes with ``render_mode="rgb_array"`` and write up to ``max_frames`` frames."""
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "osmesa")
    import imageio

    from sb3_pref.envs.make import env_suite, make_env

    kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
    if env_suite(env_name) == "metaworld":
        kwargs.update(width=size, height=size)
        if camera is not None:
            kwargs["camera_name"] = camera
    env = make_env(env_name, seed=seed, **kwargs)
    # MetaWorld's corner camera renders upside down; its default camera is upright.
    flip = camera == "corner"
    frames: list[np.ndarray] = []
    try:
        for ep in range(n_episodes):
            obs, _ = env.reset(seed=seed + ep)
            done = False
            while not done and len(frames) < max_frames:
                frame = env.render()
                if frame is None:
                    raise RuntimeError(f"{env_name} returned no frame from render()")
                frames.append(np.ascontiguousarray(frame[::-1] if flip else frame))
                action, _ = model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps)
    else:
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    return path


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from sb3_pref.envs.make import make_env
    from sb3_pref.evaluation import evaluate

    try:
        if args.algo not in ALGOS:
            raise ValueError(f"unknown algo {args.algo!r}; available: {', '.join(ALGOS)}")
        if args.run is None and args.env is None:
            raise ValueError("give --run PATH or --env NAME (with -f and --exp-id)")
        run = Path(args.run) if args.run is not None else find_run(args.folder, args.algo, args.env, args.exp_id)
        model, config = load_run(run, args.device)
    except (ValueError, FileNotFoundError) as exc:
        print(f"zoo/enjoy.py: error: {exc}", file=sys.stderr)
        return 2
    env_name = config["env"]
    env = make_env(env_name, seed=args.seed)
    try:  # the same episodes as the video: episode i is reset with seed + i
        scores = evaluate(model, env, n_episodes=args.n_episodes, seed=args.seed, n_envs=args.n_envs)
    except ValueError as exc:  # a bad -n or --n-envs
        print(f"zoo/enjoy.py: error: {exc}", file=sys.stderr)
        return 2
    finally:
        env.close()
    scores = {k: (float(v) if isinstance(v, (float, np.floating, int, np.integer)) else v) for k, v in scores.items()}
    print(json.dumps({"run": str(run), "env": env_name, **scores}, indent=2, default=str))
    if not args.no_render:
        path = Path(args.video) if args.video else run / "videos" / f"{env_name}.gif"
        try:
            record_video(
                model, env_name, path, args.video_episodes, args.seed, args.fps, args.max_frames, args.size, args.camera
            )
            print(f"video: {path}")
        except Exception as exc:  # rendering depends on the machine (GL, codecs) and the env
            print(f"no video: rendering {env_name} failed ({type(exc).__name__}: {exc})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
