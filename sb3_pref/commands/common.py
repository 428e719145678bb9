"""Flags that several commands share."""

from __future__ import annotations

import argparse
from typing import Any


def add_import_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="MODULE",
        help="import MODULE first (repeatable): a module of yours that registers augmenters, reward models or "
        "algorithms (docs/adding-an-augmenter.md); installed packages can use the sb3_pref.plugins entry point",
    )  # fmt: skip


def add_trust_arguments(parser: Any, mismatch: bool = True) -> None:
    parser.add_argument(
        "--trust-pickle", action="store_true", default=False,
        help="load pickled inputs (LiRE .pkl datasets, Uni-RLHF/PT label pickles) in full; by default only numpy "
        "arrays and builtin containers load, because a pickle can run code (docs/formats.md#pickles)",
    )  # fmt: skip
    if mismatch:
        parser.add_argument(
            "--allow-mismatch", action="store_true", default=False,
            help="use a labels file although it records another dataset's fingerprint",
        )  # fmt: skip


# rl-zoo's --seed -1 (any negative value): a random seed, drawn here and recorded as the run's seed.
RANDOM_SEED_HELP = "-1: a random seed, drawn once and recorded (pass it back to repeat the run)"
MAX_RANDOM_SEED = 2**31


def resolve_seed(args: argparse.Namespace, verbose: bool = True) -> None:
    """``--seed -1`` (rl-zoo: any negative seed) draws a random seed in [0, 2**31) and puts it into ``args.seed``
    and into the recorded command line (``args._argv``), so that config.yml, summary.json, command.txt and a
    resume point all hold the seed that ran."""
    if args.seed is None or args.seed >= 0:
        return
    import random

    seed = random.SystemRandom().randrange(MAX_RANDOM_SEED)
    argv = list(getattr(args, "_argv", None) or [])
    for i, token in enumerate(argv):
        if token == "--seed" and i + 1 < len(argv):
            argv[i + 1] = str(seed)
        elif token.startswith("--seed="):
            argv[i] = f"--seed={seed}"
    if argv:
        args._argv = argv
    args.seed = seed
    if verbose:
        print(f"[sb3-pref] --seed -1: drew seed {seed}", flush=True)
