"""``sb3-pref collect``: collect an offline dataset (or load it from the cache) and print its card."""

from __future__ import annotations

import argparse

from sb3_pref.commands.common import RANDOM_SEED_HELP, resolve_seed
from sb3_pref.data.collect import SOURCES, collect_dataset
from sb3_pref.data.collect.lire import CUTS, DEFAULT_CHECKPOINT_EVERY, lire_buffer, lire_steps
from sb3_pref.envs.make import env_suite
from sb3_pref.utils import DataError
from sb3_pref.zoo.hyperparams import parse_env_kwargs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--env",
        required=True,
        help="MetaWorld task (box-close), DMControl domain-task (walker-walk) or gymnasium id (Pendulum-v1)",
    )
    parser.add_argument(
        "--source",
        choices=SOURCES,
        default=None,
        help="scripted experts (MetaWorld default), sac replay buffer (default elsewhere) or a policy",
    )
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--episodes", type=int, default=None, help="number of episodes (scripted 300, policy 100)")
    size.add_argument("--steps", type=int, default=None, help="number of transitions (sac default 100000)")
    parser.add_argument("--seed", type=int, default=0, help=f"seed (default 0; {RANDOM_SEED_HELP})")
    parser.add_argument("--out", default=None, help="write the .npz here instead of the cache ($SB3_PREF_DATA/datasets)")
    parser.add_argument("--force", action="store_true", help="collect again and overwrite an existing file")
    parser.add_argument("--policy", default=None, help="an SB3 model .zip or 'random' (implies --source policy)")
    parser.add_argument("--deterministic", action="store_true", help="for --source policy: deterministic actions")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorter episodes (e.g. for quick tests)")
    parser.add_argument(
        "--obs-order",
        choices=("dm_control", "alphabetical"),
        default=None,
        help="DMControl observation key order (default dm_control, as dmc2gym and LiRE's files)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--n-jobs", type=int, default=None, metavar="N",
        help="worker processes playing the scripted/policy episodes (the same bytes as 1; default: as many as torch "
        "threads, -1: every core, both one per 25,000 steps at most; 1: this process)",
    )  # fmt: skip
    lire = parser.add_argument_group("SAC replay buffers as LiRE's (--source sac)")
    lire.add_argument(
        "--until-success", type=float, default=None, metavar="F",
        help="stop SAC once its last --success-window episodes succeed at this fraction (--steps: the cap)",
    )  # fmt: skip
    lire.add_argument("--success-window", type=int, default=None, metavar="N", help="episodes --until-success looks at (10)")
    lire.add_argument(
        "--keep-last", type=int, default=None, metavar="N",
        help="keep the newest whole episodes holding at most N transitions (a replay buffer of size N)",
    )  # fmt: skip
    lire.add_argument(
        "--runs", type=int, default=None, metavar="N",
        help="N SAC runs (seeds --seed, --seed+1, ...), their buffers concatenated (LiRE: 3); each run is cached, so "
        "a killed collection restarts at the run it was in",
    )  # fmt: skip
    lire.add_argument(
        "--sac-update", choices=("fused", "sb3"), default=None,
        help="SAC's gradient step: fused (default; sb3_pref.algos.sac, same losses, ~1.6x faster per update) or sb3 "
        "(SB3's own train(): the datasets and cache names of before)",
    )  # fmt: skip
    lire.add_argument(
        "--sac-params", nargs="+", default=None, metavar="KEY:VALUE",
        help="SAC's constructor arguments, as rl-zoo's -params (batch_size:512 ent_coef:auto_0.1 "
        "'policy_kwargs:{net_arch: [256, 256, 256]}'); with --lire, over the protocol's (lire.LIRE_SAC and the task's lire.LIRE_SAC_TASK)",
    )  # fmt: skip
    lire.add_argument(
        "--lire", action="store_true",
        help="LiRE's protocol: the first q x 100k transitions of SAC on the task (q per task: sb3_pref.data.collect.lire."
        "LIRE_Q), resumable; the card gets steps, success fraction, return histogram and fingerprint. One run unless "
        "--runs (LiRE: 3)",
    )  # fmt: skip
    lire.add_argument(
        "--cut", choices=CUTS, default=None,
        help="with --lire: q (default: the first q x 100k transitions) or success50 (our own SAC run up to where its "
        "last 50 episodes first succeed at 50 %%, past q x 100k if it must, --steps: the cap, default 1,000,000; the "
        "card reports both cuts; the whole run stays beside it as NAME.run.npz)",
    )  # fmt: skip
    lire.add_argument(
        "--q-buffer", default=None, metavar="NPZ",
        help="with --cut success50: the same seed's q-cut buffer, if its SAC reached 50 %% within it (the buffer is "
        "then its prefix; no SAC runs)",
    )  # fmt: skip
    lire.add_argument(
        "--checkpoint-every", type=int, default=None, metavar="N",
        help="checkpoint SAC every N steps (a multiple of the episode length) so that a killed collection resumes "
        "bit for bit (rerun the same command); --lire: 10000",
    )  # fmt: skip
    lire.add_argument("--checkpoint-dir", default=None, help="where the checkpoints go (default: <dataset>.ckpt/ beside it)")
    parser.add_argument(
        "--trust-pickle", action="store_true",
        help="load the --policy zip: an SB3 zip holds cloudpickled objects (schedules, spaces) whose loading runs code "
        "from the file, so only for models you made or trust",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    resolve_seed(args)
    env_kwargs = {}
    if args.max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = args.max_episode_steps
    if args.obs_order is not None:
        env_kwargs["obs_order"] = args.obs_order
    source, policy = args.source, args.policy
    if policy is not None and source is None:
        source = "policy"
    if source == "policy" and policy is None:
        policy = "random"
    if source != "policy" and policy is not None:
        raise DataError(f"--policy is only used with --source policy, not --source {source}", field="policy")
    sizes = {"--episodes": args.episodes, "--steps": args.steps, "--max-episode-steps": args.max_episode_steps}
    for flag, value in sizes.items():
        if value is not None and value < 1:
            raise DataError(f"must be a positive integer, got {value}", field=flag)
    if args.lire or args.cut or args.q_buffer:
        return _run_lire(args, source, policy)
    sac = {"until_success": args.until_success, "success_window": args.success_window, "keep_last": args.keep_last,
           "runs": args.runs, "sac_update": args.sac_update, "sac_kwargs": _sac_params(args)}  # fmt: skip
    sac = {k: v for k, v in sac.items() if v is not None}
    effective = source or ("scripted" if env_suite(args.env) == "metaworld" else "sac")
    if sac and effective != "sac":
        flags = ", ".join("--sac-params" if k == "sac_kwargs" else "--" + k.replace("_", "-") for k in sac)
        raise DataError(f"{flags} only apply to --source sac, not --source {effective}", field="source")
    if args.success_window is not None and args.until_success is None:
        raise DataError("--success-window needs --until-success", field="success_window")
    resume = {"checkpoint_every": args.checkpoint_every, "checkpoint_dir": args.checkpoint_dir}
    resume = {k: v for k, v in resume.items() if v is not None}
    if resume and effective != "sac":
        raise DataError("--checkpoint-every and --checkpoint-dir only apply to --source sac, not --source "
                        f"{effective}", field="source")  # fmt: skip
    if args.checkpoint_dir is not None and args.checkpoint_every is None:
        raise DataError("--checkpoint-dir needs --checkpoint-every", field="checkpoint_dir")
    if policy not in (None, "random"):
        from pathlib import Path

        if not Path(policy).exists():
            raise DataError("policy file not found", policy, "--policy")
        if not args.trust_pickle:
            raise DataError(
                "an SB3 model zip holds cloudpickled objects, and loading it runs code from the file; pass "
                "--trust-pickle if you made this model or trust it",
                policy,
                "--policy",
            )
    collect_dataset(
        args.env,
        source=source,
        n_episodes=args.episodes,
        n_steps=args.steps,
        seed=args.seed,
        out=args.out,
        force=args.force,
        progress=not args.no_progress,
        policy=policy,
        deterministic=args.deterministic,
        env_kwargs=env_kwargs,
        n_jobs=args.n_jobs,
        **sac,
        **resume,
    )
    return 0


def _run_lire(args: argparse.Namespace, source: str | None, policy: str | None) -> int:
    """``--lire`` (with ``--cut`` and ``--q-buffer``): LiRE's protocol, whose flags fix the data."""
    if not args.lire:
        raise DataError(f"{'--cut' if args.cut else '--q-buffer'} goes with --lire", field="lire")
    if args.q_buffer is not None and args.cut != "success50":
        raise DataError("--q-buffer goes with --cut success50", field="q_buffer")
    cut = args.cut or "q"
    fixed = {"--steps": None if cut == "success50" else args.steps, "--episodes": args.episodes,
             "--until-success": args.until_success, "--success-window": args.success_window,
             "--keep-last": args.keep_last, "--policy": policy, "--max-episode-steps": args.max_episode_steps}  # fmt: skip
    given = [flag for flag, value in fixed.items() if value is not None]
    if source not in (None, "sac"):
        given.insert(0, f"--source {source}")
    if given:
        raise DataError(f"--lire fixes the data ({', '.join(given)} cannot be given with it)", field="lire")
    lire_steps(args.env)  # a task of LiRE's, before anything runs
    if cut == "success50" and args.runs not in (None, 1):
        raise DataError(f"--cut success50 is one SAC run's own 50 % point; got --runs {args.runs}", field="runs")
    size = {} if args.steps is None else {"max_steps": args.steps}
    params = _sac_params(args)
    if params and args.q_buffer is not None:
        raise DataError("--sac-params cannot go with --q-buffer (no SAC runs: the q buffer's SAC made the data)",
                        field="sac_params")  # fmt: skip
    lire_buffer(args.env, seed=args.seed, runs=args.runs or 1, out=args.out, cut=cut, q_buffer=args.q_buffer,
                force=args.force, progress=not args.no_progress, **size,
                checkpoint_every=args.checkpoint_every or DEFAULT_CHECKPOINT_EVERY,
                checkpoint_dir=args.checkpoint_dir, **({"sac_update": args.sac_update} if args.sac_update else {}),
                **({"sac_kwargs": params} if params else {}))  # fmt: skip
    return 0


def _sac_params(args: argparse.Namespace) -> dict | None:
    """``--sac-params key:value ...`` as a dict (values as in -params), None when not given."""
    if args.sac_params is None:
        return None
    return parse_env_kwargs(args.sac_params, "--sac-params", example="batch_size:512")
