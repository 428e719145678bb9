"""``sb3-pref train`` / ``python zoo/train.py``: the rl-zoo flags plus the preference flags, handed to the zoo's
``Experiment`` (``sb3_pref.zoo.experiment``), which runs the pipeline and trains a policy.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from sb3_pref.algos import ALGOS
from sb3_pref.commands.common import NotApplicable, add_import_argument, add_trust_arguments, refuse_not_applicable
from sb3_pref.precision import PRECISIONS
from sb3_pref.pipeline.config import ConfigError
from sb3_pref.utils import DataError, one_line
from sb3_pref.zoo.experiment import Experiment


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The rl-zoo flags plus the preference flags."""
    parser.add_argument("--algo", type=str, default="iql", help=f"RL algorithm ({', '.join(ALGOS)}, or one you registered)")
    parser.add_argument(
        "--env", type=str, default=None,
        help="environment name (MetaWorld short name, DMC domain-task, gym id); required unless --resume",
    )
    parser.add_argument(
        "-n", "--n-timesteps", type=int, default=None,
        help="gradient steps (offline: rl-zoo counts env steps; overrides <algo>.n_timesteps)",
    )  # fmt: skip
    parser.add_argument(
        "-i", "--trained-agent", type=str, default="", metavar="PATH.zip",
        help="continue training a saved model (rl-zoo's -i): its weights and optimizer state, this run's "
        "hyperparameters; the step count starts at 0",
    )  # fmt: skip
    parser.add_argument(
        "--num-threads", type=int, default=-1, help="torch threads (-1: torch's default; recorded in summary.json)"
    )
    parser.add_argument(
        "--log-interval", type=int, default=-1,
        help="gradient steps between progress.csv training rows (rl-zoo counts episodes or rollouts; -1: "
        "<algo>.log_interval from the yml, -2: no training rows)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=None, help="seed of the score/reward models, augmenter and policy (default 0)"
    )
    parser.add_argument("-f", "--log-folder", type=str, default="logs", help="log folder")
    parser.add_argument(
        "--eval-freq", type=int, default=None,
        help="evaluate every N gradient steps (-1: no evaluation; default eval.eval_freq from the yml)",
    )  # fmt: skip
    parser.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (default eval.eval_episodes)")
    parser.add_argument(
        "--n-eval-envs", type=_n_eval_envs_arg, default=None, metavar="N|auto",
        help="evaluation worker processes (1: in this process; auto: 2 on MetaWorld/DMControl with >= 2 CPUs, else 1)",
    )  # fmt: skip
    parser.add_argument(
        "-params", "--hyperparams", type=str, nargs="+", default=[], metavar="KEY:VALUE",
        help="override hyperparameters, e.g. augmentation.z:2.5 n_timesteps:50000",
    )  # fmt: skip
    parser.add_argument("-conf", "--conf-file", type=str, default=None, help="custom hyperparameter yml file")
    parser.add_argument("--device", type=str, default=None, help="torch device (auto, cpu, cuda, cuda:N, mps; default auto)")
    parser.add_argument(
        "--precision", type=str, default=None, choices=PRECISIONS,
        help="matmul precision of the score and reward models and the policy learner (sets score.precision, "
        "reward.precision and <algo>.precision; auto: bf16 where the CPU/GPU has fast bf16, see docs/precision.md)",
    )  # fmt: skip
    parser.add_argument("-P", "--progress", action="store_true", default=False, help="show progress bars")
    parser.add_argument(
        "--save-freq", type=int, default=-1, help="save a checkpoint (rl_model_<N>_steps.zip) every N gradient steps"
    )
    parser.add_argument(
        "--resume-freq", type=int, default=None,
        help="write a resume point every N gradient steps (default: at every evaluation; -1: none); docs/zoo.md#resuming",
    )
    parser.add_argument(
        "--resume", type=str, default=None, metavar="RUN_DIR",
        help="continue a killed run from its last resume point, with the run's own command line (no other flags "
        "but --verbose)",
    )
    parser.add_argument(
        "-tb", "--tensorboard-log", type=str, default="", help="TensorBoard log folder (<dir>/<env>/<algo>_<id>)"
    )
    parser.add_argument(
        "--env-kwargs", type=str, nargs="+", default=[], metavar="KEY:VALUE",
        help="keyword arguments of make_env for the training and evaluation envs, e.g. max_episode_steps:200",
    )  # fmt: skip
    parser.add_argument(
        "--eval-env-kwargs", type=str, nargs="+", default=None, metavar="KEY:VALUE",
        help="keyword arguments of make_env for the evaluation envs instead of --env-kwargs (as rl-zoo: they "
        "replace them, they are not merged)",
    )  # fmt: skip
    parser.add_argument(
        "-uuid", "--uuid", action="store_true", default=False,
        help="append a uuid4 to the run folder's name (<env>_<id>_<uuid>), as rl-zoo does",
    )  # fmt: skip
    opt = parser.add_argument_group("hyperparameter search (Optuna; docs/zoo.md#tuning)")
    opt.add_argument("-optimize", "--optimize-hyperparameters", action="store_true", default=False,
                     help="search the space of sb3_pref.zoo.optimize.SEARCH_SPACE instead of one run")  # fmt: skip
    opt.add_argument(
        "--n-trials", type=int, default=10,
        help="trials of the search in this process (default 10, rl-zoo's 500: each trial is a whole offline run, "
        "minutes on 2 cores)",
    )  # fmt: skip
    opt.add_argument(
        "--max-total-trials", type=int, default=None,
        help="trials of the whole study, counted over every process of a --storage (complete, running and pruned "
        "ones); takes precedence over --n-trials",
    )  # fmt: skip
    opt.add_argument("--n-jobs", type=int, default=1, help="trials run in parallel threads")
    opt.add_argument(
        "--sampler", type=str, default="tpe", choices=("tpe", "random", "auto"),
        help="Optuna sampler (auto: OptunaHub's AutoSampler, as rl-zoo; needs optunahub and a network connection)",
    )  # fmt: skip
    opt.add_argument(
        "--pruner", type=str, default="median", choices=("halving", "median", "none"),
        help="Optuna pruner (halving: SuccessiveHalvingPruner with rl-zoo's settings)",
    )  # fmt: skip
    opt.add_argument(
        "--n-startup-trials", type=int, default=3,
        help="trials before the sampler and pruner act (default 3, rl-zoo's 10, to match our 10 trials)",
    )  # fmt: skip
    opt.add_argument(
        "--n-evaluations", type=int, default=None,
        help="evaluations per trial (every n_timesteps // N gradient steps) instead of --eval-freq; default: "
        "eval.eval_freq (rl-zoo: one per 100k steps)",
    )  # fmt: skip
    opt.add_argument(
        "--optimization-log-path", type=str, default=None, metavar="DIR",
        help="put the trials' run folders in DIR/trial_<n>/ (default <log-folder>/<algo>/<env>_optimize/; "
        "they are always kept: best.yml is copied from the best one)",
    )  # fmt: skip
    opt.add_argument(
        "--no-optim-plots", action="store_true", default=False,
        help="do not write optimization_history.png and param_importances.png next to study.json",
    )  # fmt: skip
    opt.add_argument(
        "--trial-id", type=int, default=None,
        help="with --storage and --study-name: train one run with that trial's hyperparameters (before -params)",
    )  # fmt: skip
    opt.add_argument("--storage", type=str, default=None,
                     help="Optuna storage URL (e.g. sqlite:///study.db): processes sharing it work on one study")  # fmt: skip
    opt.add_argument("--study-name", type=str, default=None, help="study name (default <algo>_<env>_<augment>)")
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: stage lines and training logs")
    add_import_argument(parser)
    pref = parser.add_argument_group("preferences")
    pref.add_argument(
        "--augment", type=str, default=None,
        help="feedback augmentation method (sb3_pref.augment.augment_methods(): none, cuda, random, confidence, "
        "uncertainty, bucket_confidence, lire, seqrank, lire+cuda, ..., or one you registered)",
    )  # fmt: skip
    pref.add_argument(
        "--reward", type=str, default=None,
        help="reward model (mr-linear, mr-exp, pt, gt: the ground truth, or one you registered)",
    )  # fmt: skip
    pref.add_argument("--n-feedback", type=int, default=None, help="labeled pairs from the scripted teacher (default 500)")
    pref.add_argument(
        "--query", type=str, default=None, choices=("random", "oprl"),
        help="how the labeled pairs are chosen: random training-split pairs, or OPRL's active selection (same budget)",
    )  # fmt: skip
    pref.add_argument(
        "--feedback-file", type=str, default=None,
        help="labels to use instead of the scripted teacher: .csv/.parquet, LiRE .txt or ranked list, Uni-RLHF/PT .pkl",
    )  # fmt: skip
    pref.add_argument("--dataset", type=str, default=None, help="offline dataset (.npz, LiRE .pkl, D4RL .hdf5, Minari folder)")
    pref.add_argument(
        "--no-cache", action="store_true", default=False, help="recompute every stage (do not read or write the cache)"
    )
    add_trust_arguments(pref)
    na = parser.add_argument_group("rl-zoo flags that do not apply offline (given, they stop with one line)")
    offline = "training is offline: the policy learns from the dataset and no env is stepped while it learns"
    na.add_argument("--vec-env", action=NotApplicable, reason=f"{offline} (evaluation workers: --n-eval-envs)")
    na.add_argument("--save-replay-buffer", action=NotApplicable, reason=f"{offline}; the data is --dataset")
    na.add_argument(
        "--truncate-last-trajectory", action=NotApplicable, reason=f"{offline}; there is no HER replay buffer to reload"
    )
    wandb = "Weights & Biases tracking is not built in; -tb DIR writes TensorBoard logs"
    for flag in ("--track", "--wandb-project-name", "--wandb-entity", "--wandb-group"):
        na.add_argument(flag, action=NotApplicable, reason=wandb)
    na.add_argument("-tags", "--wandb-tags", action=NotApplicable, reason=wandb, nargs="*")


def _n_eval_envs_arg(text: str) -> int | str:
    """``--n-eval-envs``: a positive integer or ``auto``."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'auto', got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zoo/train.py", description="Offline preference-based RL: the pipeline and a policy."
    )
    add_arguments(parser)
    return parser


def run(args: argparse.Namespace, after_eval: Any = None) -> int:
    """Hand the parsed arguments to the zoo: ``Experiment(args, build_parser(), after_eval).run()``.
    ``after_eval(step, scores)`` is called after every evaluation (False stops)."""
    refused = refuse_not_applicable(args)
    if refused is not None:
        raise ConfigError(refused)
    return Experiment(args, build_parser(), after_eval).run()


def main(argv: list[str] | None = None) -> int:
    """``zoo/train.py`` entry point (``sb3-pref train`` goes through ``sb3_pref.commands.main``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args._argv = argv
    try:
        return int(run(args) or 0)
    except (DataError, FileExistsError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"zoo/train.py: error: {one_line(msg)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
