"""Keep a benchmark grid's finished runs in the repository, run by run, so that a grid longer than one session
continues on a fresh machine. This is this repository's own bookkeeping, not the library's: ``zoo/benchmark.py``
only writes runs under ``--out`` and skips the jobs whose run folder holds a ``summary.json``.

    # beside a running grid: copy each finished run's summary.json (and evaluations.npz up to 1 MB) into
    # DIR/runs/<env>/<method>/seed_<s>/, add its row to DIR/results.csv, and commit those files (one commit a run)
    python benchmarks/checks/publish_runs.py publish --out logs/grid --to docs/benchmark/grid --git-commit --watch 60

    # on a fresh machine, before the grid's command: the published runs count as finished under --out
    python benchmarks/checks/publish_runs.py restore --from docs/benchmark/grid --out logs/grid

``restore`` writes ``<out>/runs/<env>/<method>/seed_<s>/published/run_0/summary.json`` (and evaluations.npz),
which ``Job.finished_run`` finds, so the grid skips the job and its aggregate takes the published figures.

    # beside lire_buffers.sh: pack each running collection's latest checkpoint (DIR/<task>.run.ckpt) into
    # benchmarks/results/lire_runs/<task>/ (sb3-pref actions pack) and commit it, so that a collection longer than
    # the machine's life continues on the next one (lire_buffers.sh unpacks it there)
    python benchmarks/checks/publish_runs.py pack --dir lire_buffers --to benchmarks/results/lire_runs --git-commit \
        --watch 3600 [--tasks box-close sweep]
"""

from __future__ import annotations

import argparse
import csv
import io
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from sb3_pref.utils import atomic_path
from sb3_pref.zoo.results import RESULT_COLUMNS, run_row

NPZ_MAX_BYTES = 1 << 20


def finished_runs(out: Path) -> list[tuple[str, str, int, Path]]:
    """(env, method, seed, run folder) of every finished run under ``out/runs`` (the latest run of each job)."""
    found = []
    for seed_dir in sorted((out / "runs").glob("*/*/seed_*")):
        runs = sorted(seed_dir.glob("*/*/summary.json"), key=lambda p: p.parent.name)
        if runs and seed_dir.name[len("seed_"):].isdigit():
            found.append((seed_dir.parent.parent.name, seed_dir.parent.name, int(seed_dir.name[5:]), runs[-1].parent))
    return found


def _add_row(path: Path, row: dict) -> None:
    """Append ``row`` to the results.csv at ``path`` unless a row of its env, method and seed is there."""
    text = path.read_text() if path.is_file() else ""
    have = {(r["env"], r["method"], r["seed"]) for r in csv.DictReader(io.StringIO(text))}
    if (row["env"], row["method"], str(row["seed"])) in have:
        return
    flat = {k: v for k, v in row.items() if not k.startswith("curve_")}
    line = pd.DataFrame([flat], columns=RESULT_COLUMNS).to_csv(index=False, header=not text, lineterminator="\n")
    with atomic_path(path) as tmp:
        tmp.write_text(text + ("" if not text or text.endswith("\n") else "\n") + line)


def _git(cwd: Path, *args: str, tries: int = 5, wait: float = 2.0) -> subprocess.CompletedProcess:
    """``git ARGS`` in ``cwd``, retried while another git process holds the index lock (someone committing beside)."""
    for attempt in range(tries):
        done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
        if done.returncode == 0 or "index.lock" not in done.stderr or attempt == tries - 1:
            return done
        time.sleep(wait)
    return done


def _commit(cwd: Path, paths: list[str], message: str, what: str) -> None:
    """``git add -A`` and ``git commit`` of ``paths`` only (relative to ``cwd``); a failure is said, not raised."""
    done = _git(cwd, "add", "-A", "--", *paths)
    if done.returncode == 0:
        done = _git(cwd, "commit", "-q", "-m", message, "--", *paths)
    if done.returncode:
        print(f"publish_runs.py: git could not commit {what}: {(done.stderr or done.stdout).strip()}", file=sys.stderr)


def publish(out: Path, to: Path, git_commit: bool) -> int:
    """Publish every finished run under ``out`` that ``to`` lacks; the number published."""
    to.mkdir(parents=True, exist_ok=True)
    n = 0
    for env, method, seed, run in finished_runs(out):
        dest = to / "runs" / env / method / f"seed_{seed}"
        if (dest / "summary.json").is_file():
            continue
        dest.mkdir(parents=True, exist_ok=True)
        evals = run / "evaluations.npz"
        if evals.is_file() and evals.stat().st_size <= NPZ_MAX_BYTES:
            with atomic_path(dest / "evaluations.npz") as tmp:
                shutil.copyfile(evals, tmp)
        with atomic_path(dest / "summary.json") as tmp:  # last: it marks the run published
            shutil.copyfile(run / "summary.json", tmp)
        relative = dest.relative_to(to).as_posix()
        _add_row(to / "results.csv", run_row(env, method, seed, dest, name=relative))
        if git_commit:
            _commit(to, [relative, "results.csv"], f"benchmark: {env} {method} seed {seed}", relative)
        print(f"published {env} {method} seed {seed} in {dest}", flush=True)
        n += 1
    return n


def pack(folder: Path, to: Path, git_commit: bool, tasks: list[str] | None = None) -> int:
    """Pack the latest checkpoint of every collection running in ``folder`` (of ``tasks`` only, if given) into
    ``to/<task>`` where it is newer than the pack there; with ``git_commit``, one commit a task. Returns how many
    were packed."""
    from sb3_pref.data.collect import checkpoint, portable
    from sb3_pref.utils import DataError

    n = 0
    for ckpt in sorted(folder.glob("*.run.ckpt")):
        task = ckpt.name[: -len(".run.ckpt")]
        if tasks is not None and task not in tasks:
            continue
        dest = to / task
        try:
            info = checkpoint.read_pointer(ckpt)
            if info is None:
                continue
            if (dest / portable.MANIFEST).is_file() and portable.read_manifest(dest)["step"] >= info["step"]:
                continue
            portable.pack(ckpt, dest)
        except DataError as exc:  # a checkpoint replaced while it was read: the next pass takes the new one
            print(f"publish_runs.py: {task}: not packed ({exc})", file=sys.stderr)
            continue
        n += 1
        step = info["step"]
        print(f"publish_runs.py: packed {task} at step {step:,} into {dest}")
        if git_commit:
            _commit(dest, ["."], f"lire_runs: {task}'s collection packed at step {step}", str(dest))
    return n


def restore(source: Path, out: Path) -> int:
    """Copy the published runs of ``source`` under ``out`` so that the grid counts them as finished."""
    n = 0
    for summary in sorted((source / "runs").glob("*/*/seed_*/summary.json")):
        seed_dir = summary.parent
        dest = out / "runs" / seed_dir.parent.parent.name / seed_dir.parent.name / seed_dir.name / "published" / "run_0"
        if (dest / "summary.json").is_file():
            continue
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("evaluations.npz", "summary.json"):
            if (seed_dir / name).is_file():
                with atomic_path(dest / name) as tmp:
                    shutil.copyfile(seed_dir / name, tmp)
        n += 1
    return n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    pub = sub.add_parser("publish", help="copy finished runs into the repository (and commit them)")
    pub.add_argument("--out", type=Path, required=True, help="the grid's --out folder")
    pub.add_argument("--to", type=Path, required=True, help="the published grid, e.g. docs/benchmark/grid")
    pub.add_argument("--git-commit", action="store_true", help="one commit per run (only those files)")
    pub.add_argument("--watch", type=float, default=None, metavar="SECONDS", help="publish again every SECONDS")
    pk = sub.add_parser("pack", help="pack the running collections' checkpoints into the repository (and commit)")
    pk.add_argument("--dir", type=Path, required=True, help="lire_buffers.sh's DIR")
    pk.add_argument("--to", type=Path, required=True, help="e.g. benchmarks/results/lire_runs")
    pk.add_argument("--git-commit", action="store_true", help="one commit per packed task (only its folder)")
    pk.add_argument("--watch", type=float, default=None, metavar="SECONDS", help="pack again every SECONDS")
    pk.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="only these tasks (default: every one)")
    res = sub.add_parser("restore", help="count the published runs as finished under --out")
    res.add_argument("--from", dest="source", type=Path, required=True)
    res.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.command == "restore":
        if not (args.source / "runs").is_dir():
            print(f"publish_runs.py: error: {args.source} holds no published runs (runs/)", file=sys.stderr)
            return 2
        print(f"restored {restore(args.source, args.out)} runs under {args.out}")
        return 0
    if args.git_commit and _git(args.to if args.to.exists() else Path.cwd(), "var", "GIT_COMMITTER_IDENT").returncode:
        print("publish_runs.py: error: --git-commit: not in a git working tree with a user identity", file=sys.stderr)
        return 2
    while True:
        if args.command == "pack":
            pack(args.dir, args.to, args.git_commit, args.tasks)
        else:
            publish(args.out, args.to, args.git_commit)
        if args.watch is None:
            return 0
        time.sleep(args.watch)


if __name__ == "__main__":
    sys.exit(main())
