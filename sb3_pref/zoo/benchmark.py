"""Benchmark grid: tasks x methods x seeds through ``sb3-pref train``, then tables and figures like the paper's Table 2.

    python zoo/benchmark.py --envs box-close dial-turn sweep-into --methods mr-linear cuda confidence gt \\
        --seeds 0 1 2 -n 50000 --n-jobs 2 --out benchmark/reduced

Each run goes to ``<out>/runs/<env>/<method>/seed_<s>/`` (a normal zoo log folder). A run whose folder already holds
a ``summary.json`` is skipped, so an interrupted benchmark resumes where it stopped (a killed run continues from its
resume point). Results: ``<out>/results.csv`` (one row per run, ``sb3_pref.zoo.results``), ``<out>/table.csv`` and
``<out>/table.md`` (mean +/- std per method and task, plus agreement and KL of the augmented pairs),
``<out>/curves.png`` (learning curves) and ``<out>/bars.png`` (``sb3_pref.zoo.plots``); with rliable installed, the
statistics of ``sb3_pref.zoo.stats`` (``stats.json``, ``stats.md``, ``aggregate.png``, ``improvement.png``,
``profiles.png``). ``--results CSV`` aggregates a results.csv without its runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import difflib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd

from sb3_pref.algos import ALGOS, learns_from_preferences
from sb3_pref.augment import AUGMENTERS, augment_methods
from sb3_pref.registry import load_entry_points, load_plugins
from sb3_pref.reward import REWARD_MODELS
from sb3_pref.utils import atomic_path, duration, one_line
from sb3_pref.zoo import paper, stats
from sb3_pref.zoo.plots import _method_colors, _plot_bars, _plot_curves, _plot_reward_quality
from sb3_pref.zoo.results import (
    LABELS,
    RESULT_COLUMNS,
    BenchmarkError,
    _metric,
    aggregate,
    collect_results,
    read_results,
    run_row,
    to_markdown,
)
from sb3_pref.zoo.resume import RESUME_JSON, trust_arguments
from sb3_pref.zoo.run_folder import run_state
from sb3_pref.zoo.stats import DEFAULT_REPS as DEFAULT_BOOTSTRAP_REPS

__all__ = [
    "BUILTIN_ORDER", "LABELS", "RESULT_COLUMNS", "TRAIN_COMMAND", "BenchmarkError", "Job", "Method", "aggregate",
    "collect_results", "make_jobs", "method_flags", "method_names", "parse_method", "read_results", "run", "run_job",
    "run_jobs", "run_order", "run_row", "time_left", "to_markdown", "write_outputs",
]  # fmt: skip


# Each run is one `sb3-pref train` process (the same code as zoo/train.py), so it works from an installed wheel.
TRAIN_COMMAND = (sys.executable, "-m", "sb3_pref.commands.train")

class Method(NamedTuple):
    """The zoo/train.py flags of one benchmark method."""

    algo: str  # --algo
    augment: str  # --augment
    reward: str | None  # --reward; None: the algorithm learns from the preferences directly (IPL, DPPO)
    query: str = "random"  # --query (passed only when not random)

# Method names follow from the registries (sb3_pref.augment.AUGMENTERS, sb3_pref.reward.REWARD_MODELS,
# sb3_pref.algos.ALGOS): "gt"; a reward model ("mr-exp": no augmentation); an augmentation method ("cuda",
# "lire+cuda": MR-linear on its F_refined); a learner of preferences ("ipl", "dppo"); "oprl" (MR-linear on OPRL's
# labels); and "X+Y" for X one of the last three kinds and Y an augmentation method ("pt+cuda", "ipl+cuda").
# BUILTIN_ORDER is Table 2's row order; docs/zoo.md lists the flags of each.
BUILTIN_ORDER = (
    "gt", "mr-linear", "mr-exp", "mr-exp+cuda", "pt", "pt+cuda", "ipl", "ipl+cuda", "oprl", "oprl+cuda", "dppo",
    "dppo+cuda", "random", "confidence", "uncertainty", "bucket_confidence", "seqrank", "lire", "cuda",
)  # fmt: skip

def parse_method(name: str) -> Method:
    """The zoo/train.py flags of benchmark method ``name`` (raises ``BenchmarkError`` for an unknown one)."""
    augments = augment_methods()
    if name == "gt":
        return Method("iql", "none", "gt")
    if name in augments:
        return Method("iql", name, "mr-linear")
    head, _, tail = name.partition("+")
    augment = tail or "none"
    if augment in augments:
        if head in REWARD_MODELS:
            return Method("iql", augment, head)
        if head in ALGOS and learns_from_preferences(head):
            return Method(head, augment, None)
        if head == "oprl":
            return Method("iql", augment, "mr-linear", "oprl")
    close = difflib.get_close_matches(name, method_names(), 1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise BenchmarkError(
        f"unknown method {name!r}{hint}; a method is gt, a reward model ({', '.join(REWARD_MODELS)}), an augmentation "
        f"method ({', '.join(a for a in augments if '+' not in a)}, lire+cuda, ...), a preference learner "
        f"({', '.join(a for a in ALGOS if learns_from_preferences(a))}), oprl, or X+<augmentation method>"
    )

def method_names() -> list[str]:
    """The built-in methods in Table 2's order, then every other name the registries give (plugins included)."""
    names = list(BUILTIN_ORDER)
    heads = [*REWARD_MODELS, *(a for a in ALGOS if learns_from_preferences(a)), "oprl"]
    extra = [*augment_methods(), *heads, *(f"{h}+{a}" for h in heads for a in augment_methods() if a != "none")]
    return names + [n for n in extra if n not in names]

def run_order(methods: list[str]) -> list[str]:
    """The order in which a task's methods run within a seed: the first that trains a score ensemble first, the
    others that use one last, the rest between. A score ensemble depends on the dataset, the labels and the seed,
    not on the augmenter that uses it, so with ``--n-jobs 2`` the later ones find the first one's models in the stage
    cache (sb3_pref/pipeline/cache.py) instead of training the same models beside it."""
    scored = [m for m in methods if _uses_score_model(m)]
    if len(scored) < 2:
        return list(methods)
    return [scored[0], *(m for m in methods if m not in scored), *scored[1:]]


def _uses_score_model(name: str) -> bool:
    augment = parse_method(name).augment.rpartition("+")[2]  # lire+cuda: CUDA uses it
    return augment in AUGMENTERS and bool(AUGMENTERS[augment].uses_score_model)


def method_flags(name: str) -> list[str]:
    """The zoo/train.py flags that select method ``name`` (``parse_method``)."""
    m = parse_method(name)
    flags = ["--algo", m.algo, "--augment", m.augment]
    if m.reward is not None:
        flags += ["--reward", m.reward]
    if m.query != "random":
        flags += ["--query", m.query]
    return flags

@dataclass(frozen=True)
class Job:
    env: str
    method: str
    seed: int
    folder: Path
    argv: tuple[str, ...]

    def finished_run(self) -> Path | None:
        """The latest run folder (by run number: _10 after _2) holding a summary.json, if this job has finished."""
        done = sorted(self.folder.glob("*/*/summary.json"), key=lambda p: _run_number(p.parent))
        return done[-1].parent if done else None

    def incomplete_runs(self) -> list[Path]:
        """Run folders of this job that a killed process left (no summary.json, no failed.json, no live owner)."""
        return [p for p in sorted(self.folder.glob("*/*_*"), key=_run_number) if p.is_dir() and run_state(p) == "incomplete"]

def _run_number(run_dir: Path) -> int:
    tail = run_dir.name.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else -1

def make_jobs(args: argparse.Namespace) -> list[Job]:
    for name in ("n_jobs", "threads"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise BenchmarkError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    load_entry_points()
    load_plugins(getattr(args, "imports", None))
    for method in args.methods:
        parse_method(method)
    for env in args.envs:  # each names a folder under --out
        if not env or env in (".", "..") or any(c in env for c in "/\\\0") or env != env.strip():
            raise BenchmarkError(f"--envs {env!r} is not a task name (a run folder under --out is named after it)")
    for seed in args.seeds:  # a grid's seeds are fixed: a drawn seed (train --seed -1) would not resume or aggregate
        if seed < 0:
            raise BenchmarkError(f"--seeds must be integers >= 0 (a grid's seeds are fixed), got {seed}")
    out = Path(args.out)
    jobs = []
    # Seed-major order: the first finished runs already fill a whole table row by row.
    for seed in args.seeds:
        for env in args.envs:
            for method in run_order(list(args.methods)):
                folder = out / "runs" / env / method / f"seed_{seed}"
                flags = method_flags(method)
                # --algo first, then the run's own flags, then the rest of the method's (the order of older runs)
                argv = [*flags[:2], "--env", env, "--seed", str(seed), "-f", str(folder), *flags[2:]]
                if args.n_timesteps is not None:
                    argv += ["-n", str(args.n_timesteps)]
                if getattr(args, "precision", None) is not None:
                    argv += ["--precision", args.precision]
                if args.dataset_dir is not None and (Path(args.dataset_dir) / f"{env}.npz").exists():
                    argv += ["--dataset", str(Path(args.dataset_dir) / f"{env}.npz")]
                for module in getattr(args, "imports", None) or []:
                    argv += ["--import", module]
                argv += list(args.train_args or [])
                jobs.append(Job(env, method, seed, folder, tuple(argv)))
    return jobs

def _say(line: str) -> None:
    """Print ``line`` in one write: ``print`` writes its text and its newline apart, so the lines of two worker
    threads could run together."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()

def run_job(job: Job, threads: int = 1) -> dict[str, Any]:
    """Run one zoo/train.py process; its output goes to ``<folder>/train.log``. The latest killed run of the job
    continues from its resume point when it left one."""
    status = {"env": job.env, "method": job.method, "seed": job.seed, "rc": 0, "seconds": 0.0}
    job.folder.mkdir(parents=True, exist_ok=True)
    argv = list(job.argv)
    killed = job.incomplete_runs()
    if killed and _resumable(killed[-1]):  # the latest killed run continues from its last resume point
        argv = ["--resume", str(killed[-1])]
        if "--verbose" in job.argv[:-1]:
            argv += ["--verbose", job.argv[job.argv.index("--verbose") + 1]]
        argv += trust_arguments(job.argv)  # the job's own trust flags: a resume never takes them from resume.json
        _say(f"[benchmark] {killed[-1]} was killed; resuming it")
    else:
        for run in killed:  # a killed run's folder without a resume point: kept for inspection, never aggregated
            _say(f"[benchmark] {run} is incomplete (its run was killed); running {job.env} {job.method} "
                 f"seed {job.seed} again")  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    with open(job.folder / "train.log", "a") as log:
        log.write(f"$ {' '.join(TRAIN_COMMAND)} {' '.join(argv)}\n")
        log.flush()
        rc = subprocess.run([*TRAIN_COMMAND, *argv], stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    return {**status, "rc": rc, "seconds": time.perf_counter() - t0}


def _resumable(run_dir: Path) -> bool:
    """Whether a killed run left a resume point (``zoo/train.py --resume`` continues it)."""
    return (run_dir / RESUME_JSON).is_file()

def prepare_datasets(jobs: list[Job], out: Path) -> None:
    """Collect each pending task's default dataset once (``sb3-pref collect``, cached), so that parallel runs of one
    task do not all collect it; a task whose job passes ``--dataset`` is skipped."""
    envs = list(dict.fromkeys(j.env for j in jobs if j.finished_run() is None and "--dataset" not in j.argv))
    for env in envs:
        log_path = out / "prepare" / f"{env}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        print(f"[benchmark] dataset for {env}: collecting or loading the cache (log: {log_path})", flush=True)
        with open(log_path, "a") as log:
            cmd = [sys.executable, "-m", "sb3_pref.commands.main", "collect", "--env", env, "--seed", "0", "--no-progress"]
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise BenchmarkError(f"collecting the {env} dataset failed (exit {rc}); see {log_path}")

def time_left(jobs: list[Job], n_jobs: int) -> str | None:
    """How long the pending jobs take, ``n_jobs`` at a time, if each takes its method's median ``total_seconds``
    over the finished runs among ``jobs`` (those resumed from a checkpoint are left out: their summary times the
    last process only). None when nothing is pending."""
    runs = [(job, job.finished_run()) for job in jobs]  # one look at each job's folder
    pending = [job for job, run in runs if run is None]
    if not pending:
        return None
    times: dict[str, list[float]] = {}
    for job, run in runs:
        if run is None:
            continue
        try:
            summary = json.loads((run / "summary.json").read_text())
            if summary.get("resumed_at_step") is None:
                times.setdefault(job.method, []).append(float(summary["total_seconds"]))
        except (OSError, ValueError, KeyError, TypeError):  # a summary without a time: no estimate from it
            continue
    methods = list(dict.fromkeys(j.method for j in pending))
    untimed = [m for m in methods if m not in times]
    if untimed:
        verb = "has" if len(untimed) == 1 else "have"
        return f"[benchmark] no time estimate yet: {', '.join(untimed)} {verb} no finished run here to time"
    median = {m: float(pd.Series(times[m]).median()) for m in methods}
    total = sum(median[j.method] for j in pending) / min(max(1, n_jobs), len(pending))
    each = ", ".join(f"{m} {duration(median[m])}" for m in methods)
    return (f"[benchmark] about {duration(total)} left at {n_jobs} at a time, at each method's median time over its "
            f"finished runs here ({each})")  # fmt: skip


def run_jobs(
    jobs: list[Job], n_jobs: int = 1, backend: str = "local", ray_address: str | None = None, threads: int | None = None
) -> list[dict[str, Any]]:
    """Run the jobs that have not finished; returns one status dict per job run."""
    todo = [j for j in jobs if j.finished_run() is None]
    skipped = len(jobs) - len(todo)
    print(
        f"[benchmark] {len(jobs)} runs: {skipped} finished before, {len(todo)} to run ({backend}, {n_jobs} at a time)",
        flush=True,
    )
    if not todo:
        return []
    if backend == "local":  # a Ray cluster runs as many at a time as it has cores for
        print(time_left(jobs, n_jobs), flush=True)
    threads = threads or max(1, (os.cpu_count() or 1) // max(1, n_jobs))
    statuses = []
    if backend == "ray":
        ray = _require_ray()
        started = not ray.is_initialized()
        if started:
            # no address: a single-node Ray on this machine (Ray >= 2.10 has no "local_mode" any more). Ray starts
            # workers at nice 15, where the runs starve beside any other busy process; they are the real work here.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(address=ray_address, include_dashboard=False, log_to_driver=False)
        # this file is a script, not an importable module: ship its functions to the workers by value
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        try:
            remote = ray.remote(num_cpus=threads)(run_job)
            refs = [remote.remote(j, threads) for j in todo]
            for status in ray.get(refs):
                _report(status)
                statuses.append(status)
        finally:
            if started:
                ray.shutdown()
        return statuses
    # Each run is its own process (zoo/train.py); the threads only wait on them.
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, n_jobs)) as pool:
        for status in pool.map(lambda j: run_job(j, threads), todo):
            _report(status)
            statuses.append(status)
    return statuses

def _require_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise BenchmarkError("--backend ray needs Ray: pip install 'sb3-pref[ray]'") from exc
    return ray

def _report(status: dict[str, Any]) -> None:
    if "skipped" in status:
        name = f"{status['env']} {status['method']} seed {status['seed']}"
        print(f"[benchmark] {name}: skipped, {status['skipped']}", flush=True)
        return
    state = "done" if status["rc"] == 0 else f"FAILED (exit {status['rc']}, see train.log)"
    print(
        f"[benchmark] {status['env']} {status['method']} seed {status['seed']}: {state} in {status['seconds']:.0f} s",
        flush=True,
    )

def write_outputs(
    out: Path, rows: list[dict[str, Any]], envs: list[str], methods: list[str], metric: str = "auto",
    bootstrap_reps: int | None = None, challenger: str | None = None, baseline: str | None = None,
) -> dict[str, Path]:
    """results.csv, table.csv, table.md, paper.md (side by side with the paper's tables, ``sb3_pref.zoo.paper``),
    curves.png (when some run has its learning curve), bars.png and reward_quality.png (when some run has a
    ``reward_pearson``) under ``out``; and the statistics of ``sb3_pref.zoo.stats`` (stats.json, stats.md,
    aggregate.png, improvement.png, profiles.png; ``bootstrap_reps`` repetitions, default 2000; the probability of
    improvement of ``challenger``, default cuda, and paired differences to ``baseline``, default mr-linear) when
    rliable is installed."""
    out.mkdir(parents=True, exist_ok=True)
    table = aggregate(rows, envs, methods, metric)
    names = ("results.csv", "table.csv", "table.md", "paper.md", "curves.png", "bars.png", "reward_quality.png")
    paths = {name: out / name for name in names}
    flat = [{k: v for k, v in r.items() if not k.startswith("curve_")} for r in rows]
    with atomic_path(paths["results.csv"]) as tmp:
        pd.DataFrame(flat, columns=RESULT_COLUMNS).to_csv(tmp, index=False)
    with atomic_path(paths["table.csv"]) as tmp:
        pd.DataFrame(table).to_csv(tmp, index=False)
    with atomic_path(paths["table.md"]) as tmp:
        tmp.write_text(to_markdown(table, envs))
    with atomic_path(paths["paper.md"]) as tmp:
        tmp.write_text(paper.to_markdown(rows, envs, methods, LABELS))
    if any(r.get("curve_steps") for r in rows):
        _plot_curves(rows, envs, methods, paths["curves.png"])
    else:  # e.g. --results: a results.csv has no curves; an earlier curves.png is left as it is
        del paths["curves.png"]
    _plot_bars(table, envs, methods, paths["bars.png"])
    if not _plot_reward_quality(rows, envs, methods, paths["reward_quality.png"]):
        del paths["reward_quality.png"]
    metric_of = {env: _metric(rows, env, metric) for env in envs}
    reps = DEFAULT_BOOTSTRAP_REPS if bootstrap_reps is None else bootstrap_reps
    try:
        paths.update(stats.write(out, rows, envs, methods, metric_of, reps, LABELS, _method_colors(methods),
                                 challenger or stats.CHALLENGER, baseline or stats.BASELINE))  # fmt: skip
    except stats.StatsUnavailable as exc:
        print(f"[benchmark] no stats.md: {exc}", flush=True)
    return paths

def run(args: argparse.Namespace) -> int:
    """The grid of ``args`` (``sb3-pref benchmark``'s flags): the runs not finished yet (``--dry-run``: their
    commands), then the tables, figures and statistics of every finished run (``--results CSV``: of its rows)."""
    results = getattr(args, "results", None)
    reps = getattr(args, "bootstrap_reps", None)
    rows: list[dict[str, Any]] | None = None
    try:
        if reps is not None and reps < 1:
            raise BenchmarkError(f"--bootstrap-reps must be >= 1, got {reps}")
        for flag in ("challenger", "baseline"):
            chosen = getattr(args, flag, None)
            if chosen is not None and chosen not in args.methods:
                raise BenchmarkError(f"--{flag} {chosen!r} is not one of --methods ({', '.join(args.methods)})")
        jobs = make_jobs(args)
        if results is not None:  # --results CSV: aggregate its rows; no run is started
            rows = read_results(Path(results), list(args.envs), list(args.methods), list(args.seeds))
            others = len(read_results(Path(results))) - len(rows)
            note = f" ({others} other rows left out: not in --envs, --methods, --seeds)" if others else ""
            print(f"[benchmark] {len(rows)} rows of {results}{note}", flush=True)
        elif args.dry_run:
            for job in jobs:
                state = "done" if job.finished_run() is not None else "pending"
                killed = job.incomplete_runs() if state == "pending" else []
                if killed and _resumable(killed[-1]):
                    note = f"  (resumes the killed run {killed[-1]})"
                else:
                    note = f"  (rerun: {len(killed)} killed run folder(s), e.g. {killed[-1]})" if killed else ""
                print(f"[{state}] {' '.join(TRAIN_COMMAND)} {' '.join(job.argv)}{note}")
            estimate = time_left(jobs, args.n_jobs)
            if estimate is not None:
                print(estimate)
            return 0
        elif args.backend == "ray" and not args.aggregate_only:
            _require_ray()
        if results is None and not args.aggregate_only:
            if not args.no_prepare:
                prepare_datasets(jobs, Path(args.out))
            statuses = run_jobs(jobs, args.n_jobs, args.backend, args.ray_address, args.threads)
            failed = [s for s in statuses if s["rc"] != 0]
            if failed:
                print(f"[benchmark] {len(failed)} run(s) failed; rerun the same command to retry them", flush=True)
        if rows is None:
            rows = collect_results(jobs)
    except BenchmarkError as exc:
        print(f"zoo/benchmark.py: error: {one_line(exc)}", file=sys.stderr)
        return 2
    methods = [m for m in method_names() if m in args.methods]  # the paper's row order, whatever order the jobs ran in
    methods += [m for m in args.methods if m not in methods]
    paths = write_outputs(Path(args.out), rows, list(args.envs), methods, args.metric, reps,
                          getattr(args, "challenger", None), getattr(args, "baseline", None))  # fmt: skip
    print(f"[benchmark] {len(rows)}/{len(jobs)} runs finished; table: {paths['table.md']}", flush=True)
    if "stats.md" in paths:
        print(f"[benchmark] statistics: {paths['stats.md']}", flush=True)
    print(paths["table.md"].read_text(), flush=True)
    return 0
