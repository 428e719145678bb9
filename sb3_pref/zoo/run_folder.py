"""A zoo run's folder: ``<log-folder>/<algo>/<env>_<id>/`` (a new id every run), its state (running, finished,
failed, incomplete), and the files written as rl-zoo writes them (``command.txt``, ``<env>/config.yml``,
``<env>/args.yml``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Any

import yaml

from sb3_pref.utils import DataError, atomic_path, make_dirs, to_json

# rl-zoo's -uuid appends "_<uuid4>" to the folder name
UUID_SUFFIX = r"(?:_[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12})?"


def run_id_pattern(env: str) -> re.Pattern[str]:
    """``<env>_<id>`` or ``<env>_<id>_<uuid>`` (``-uuid``); group 1 is the id."""
    return re.compile(rf"^{re.escape(env)}_(\d+){UUID_SUFFIX}$")


def new_run_dir(log_folder: str | os.PathLike, algo: str, env: str, uuid_str: str = "") -> Path:
    """``<log_folder>/<algo>/<env>_<id>`` with id = 1 + the largest existing id; created, never reused.
    ``uuid_str`` (``-uuid``: ``_<uuid4>``) is appended to the name, as rl-zoo does."""
    base = make_dirs(Path(log_folder) / algo)
    pattern = run_id_pattern(env)
    ids = [int(m.group(1)) for p in base.iterdir() if (m := pattern.match(p.name))]
    run_id = max(ids, default=0) + 1
    while True:
        path = base / f"{env}_{run_id}{uuid_str}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            run_id += 1
        except OSError as exc:
            raise DataError(f"cannot create the run folder ({exc.strerror or exc})", path) from exc


# A run folder holds this from its start until summary.json or failed.json is written: left behind, it marks a run
# that was killed (run_state tells which).
RUNNING = "running.json"
# episode i of every evaluation during training is reset with seed + EVAL_SEED_OFFSET + i, of the final one with
# seed + FINAL_SEED_OFFSET + i (docs/zoo.md#evaluation)
EVAL_SEED_OFFSET, FINAL_SEED_OFFSET = 1000, 2000
# eval.seed_scheme: "shifted" (the offsets above added to the run seed: runs of seeds 0, 1, 2 share 48 of their 50
# final start states; the scheme of the committed grids) or "disjoint" (each run seed owns the block
# [seed * SEED_BLOCK, (seed + 1) * SEED_BLOCK): no start state is shared between run seeds, and every method of
# one seed plays the same ones)
SEED_SCHEMES = ("shifted", "disjoint")
SEED_BLOCK = 100_000
# disjoint: at most this many episodes per evaluation, so that the in-training block (offset 1000) stays below the
# final one (offset 2000) and the final one inside the seed's block
MAX_EVAL_EPISODES, MAX_FINAL_EPISODES = FINAL_SEED_OFFSET - EVAL_SEED_OFFSET, SEED_BLOCK - FINAL_SEED_OFFSET


def eval_seeds(seed: int, scheme: str = "shifted") -> tuple[int, int]:
    """(the first reset seed of every in-training evaluation, that of the final one) of run seed ``seed``: episode
    i of an evaluation is reset with ``first + i``."""
    if scheme == "shifted":
        base = seed
    elif scheme == "disjoint":
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise DataError(f"eval.seed_scheme 'disjoint' needs a run seed >= 0, got {seed!r}", field="seed")
        base = seed * SEED_BLOCK
    else:
        raise DataError(f"unknown seed scheme {scheme!r}; expected one of {SEED_SCHEMES}", field="eval.seed_scheme")
    return base + EVAL_SEED_OFFSET, base + FINAL_SEED_OFFSET


def run_state(run_dir: str | os.PathLike) -> str:
    """``finished`` (summary.json), ``failed`` (failed.json), ``running`` (a live process on this host holds it),
    or ``incomplete`` (killed: neither file, and no live owner)."""
    run_dir = Path(run_dir)
    if (run_dir / "summary.json").exists():
        return "finished"
    if (run_dir / "failed.json").exists():
        return "failed"
    try:
        owner = json.loads((run_dir / RUNNING).read_text())
    except (OSError, ValueError):
        return "incomplete"
    if not isinstance(owner, dict):
        return "incomplete"
    if owner.get("host") == socket.gethostname():
        try:
            pid = int(owner["pid"])
            if pid <= 0:  # kill(0 or -1) would ask about a whole group
                return "incomplete"
            os.kill(pid, 0)
            return "running"
        except (OSError, KeyError, ValueError, TypeError, OverflowError):
            return "incomplete"
    return "running"  # another host's run: assume alive


def write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_json(data), indent=2) + "\n")


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(to_json(data), sort_keys=False))


def write_zoo_params(folder: Path, algo_section: dict[str, Any], args: argparse.Namespace) -> None:
    """rl-zoo's ``<env>/config.yml`` (the algorithm's hyperparameters, sorted) and ``<env>/args.yml`` (the command
    line's arguments, sorted), written as rl-zoo writes them, so its enjoy and push tools can read the run."""
    make_dirs(folder)
    hyperparams = OrderedDict((k, to_json(algo_section[k])) for k in sorted(algo_section))
    arguments = {k: v for k, v in vars(args).items() if not k.startswith("_")}
    ordered = OrderedDict((k, to_json(arguments[k])) for k in sorted(arguments))
    for name, data in (("config.yml", hyperparams), ("args.yml", ordered)):
        with atomic_path(folder / name) as tmp:
            tmp.write_text(yaml.dump(data))


def run_argv(args: argparse.Namespace) -> list[str]:
    """The run's own arguments (what ``command.txt`` shows after the program name)."""
    return list(getattr(args, "_argv", None) or sys.argv[1:])


def command_line(args: argparse.Namespace) -> str:
    argv = run_argv(args)
    if getattr(args, "command", None) == "train":  # sb3-pref train: _argv holds the arguments after "train"
        return shlex.join(["sb3-pref", "train", *argv])
    prog = sys.argv[0] if sys.argv and sys.argv[0] else "zoo/train.py"
    if Path(prog).name == "sb3-pref":
        return shlex.join(["sb3-pref", *argv])
    return shlex.join(["python", prog, *argv])
