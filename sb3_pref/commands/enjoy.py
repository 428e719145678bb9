"""``sb3-pref enjoy`` / ``python zoo/enjoy.py``: rl-zoo's enjoy flags, handed to ``sb3_pref.zoo.enjoy.run`` (load a
trained run, evaluate it, record a video)."""

from __future__ import annotations

import argparse
import sys

from sb3_pref.commands.common import NotApplicable, add_import_argument, refuse_not_applicable
from sb3_pref.zoo import enjoy as zoo_enjoy
from sb3_pref.zoo.enjoy import DEFAULT_EPISODES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zoo/enjoy.py", description="Evaluate a trained run and record a video.")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags (``sb3-pref enjoy`` and ``zoo/enjoy.py``)."""
    p.add_argument("--algo", type=str, default="iql")
    p.add_argument("--env", type=str, default=None, help="env of the run (with -f and --exp-id)")
    p.add_argument("-f", "--folder", type=str, default="logs", help="log folder (rl-zoo's default: rl-trained-agents)")
    p.add_argument(
        "--exp-id", type=int, default=0,
        help="run id: <folder>/<algo>/<env>_<id> (0: the latest; -1: no run folder, the model and config.yml are "
        "in <folder>/<algo>)",
    )  # fmt: skip
    p.add_argument("--run", type=str, default=None, help="a run folder (instead of --env/-f/--exp-id)")
    p.add_argument(
        "-n", "--n-timesteps", type=int, default=None,
        help="evaluate for this many timesteps, one episode after another (as rl-zoo); the finished episodes are "
        f"reported (default: {DEFAULT_EPISODES} episodes, not rl-zoo's 1000 timesteps)",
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
    p.add_argument(
        "--deterministic", action="store_true",
        help="the policy's mean action; the default (rl-zoo: deterministic except on Atari and MiniGrid, which "
        "offline continuous-action learners do not play)",
    )  # fmt: skip
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (evaluation and video)")
    p.add_argument(
        "--env-kwargs", type=str, nargs="+", default=None, metavar="KEY:VALUE",
        help="keyword arguments of make_env, updating the run's own (its config.yml env_kwargs, as trained)",
    )  # fmt: skip
    p.add_argument(
        "--n-envs", type=int, default=1,
        help="evaluation worker processes for --n-episodes (1: in this process); the episodes run side by side either way",
    )  # fmt: skip
    p.add_argument("--num-threads", type=int, default=-1, help="torch threads (-1: torch's default)")
    p.add_argument(
        "--reward-log", type=str, default="", metavar="DIR",
        help="write the episodes to DIR/0.monitor.csv (SB3 Monitor's format: r, l, t, plus is_success and seed)",
    )  # fmt: skip
    p.add_argument(
        "--custom-objects", action="store_true",
        help="load the zip without its pickled schedules (learning_rate and lr_schedule become 0.0), as rl-zoo "
        "does to load models saved by other Python versions",
    )  # fmt: skip
    p.add_argument("-P", "--progress", action="store_true", help="show a progress bar (episodes, or timesteps with -n)")
    p.add_argument("--verbose", type=int, default=1, help="0: the JSON only; 1: also 'Loading <zip>' (stderr)")
    add_import_argument(p)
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
    na = p.add_argument_group("rl-zoo flags that do not apply (given, they stop with one line)")
    na.add_argument(
        "--norm-reward", action=NotApplicable,
        reason="no run is trained with VecNormalize (rewards come from the dataset or the learned reward model)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """``sb3_pref.zoo.enjoy.run``, its errors prefixed with the command that was run."""
    prog = "sb3-pref enjoy" if getattr(args, "command", None) == "enjoy" else "zoo/enjoy.py"
    refused = refuse_not_applicable(args)
    if refused is not None:
        print(f"{prog}: error: {refused}", file=sys.stderr)
        return 2
    return zoo_enjoy.run(args, prog=prog)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
