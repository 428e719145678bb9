"""Benchmark grid: tasks x methods x seeds through ``sb3-pref train``, then tables and figures like the paper's Table 2.

    python zoo/benchmark.py --envs box-close dial-turn sweep-into --methods mr-linear cuda confidence gt \\
        --seeds 0 1 2 -n 50000 --n-jobs 2 --out benchmark/reduced

Each run goes to ``<out>/runs/<env>/<method>/seed_<s>/`` (a normal zoo log folder). A run whose folder already holds
a ``summary.json`` is skipped, so an interrupted benchmark resumes where it stopped. Results: ``<out>/results.csv``
(one row per run), ``<out>/table.csv`` and ``<out>/table.md`` (mean +/- std per method and task, plus agreement and
KL of the augmented pairs), ``<out>/curves.png`` (learning curves) and ``<out>/bars.png``; with rliable installed,
the statistics of ``sb3_pref.zoo.stats`` (``stats.json``, ``stats.md``, ``aggregate.png``, ``improvement.png``,
``profiles.png``). ``--results CSV`` aggregates a results.csv without its runs; ``--publish DIR [--git-commit]`` copies
(and commits) each run's summary as it finishes, and skips the runs published there.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sb3_pref.zoo.stats import DEFAULT_REPS as DEFAULT_BOOTSTRAP_REPS

# Each run is one `sb3-pref train` process (the same code as zoo/train.py), so it works from an installed wheel.
TRAIN_COMMAND = (sys.executable, "-m", "sb3_pref.zoo_cli")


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
    from sb3_pref.algos import ALGOS, learns_from_preferences
    from sb3_pref.augment import augment_methods
    from sb3_pref.reward import REWARD_MODELS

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
    import difflib

    close = difflib.get_close_matches(name, method_names(), 1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise BenchmarkError(
        f"unknown method {name!r}{hint}; a method is gt, a reward model ({', '.join(REWARD_MODELS)}), an augmentation "
        f"method ({', '.join(a for a in augments if '+' not in a)}, lire+cuda, ...), a preference learner "
        f"({', '.join(a for a in ALGOS if learns_from_preferences(a))}), oprl, or X+<augmentation method>"
    )


def method_names() -> list[str]:
    """The built-in methods in Table 2's order, then every other name the registries give (plugins included)."""
    from sb3_pref.algos import ALGOS, learns_from_preferences
    from sb3_pref.augment import augment_methods
    from sb3_pref.reward import REWARD_MODELS

    names = list(BUILTIN_ORDER)
    heads = [*REWARD_MODELS, *(a for a in ALGOS if learns_from_preferences(a)), "oprl"]
    extra = [*augment_methods(), *heads, *(f"{h}+{a}" for h in heads for a in augment_methods() if a != "none")]
    return names + [n for n in extra if n not in names]


LABELS = {
    "gt": "Ground Truth", "mr-linear": "MR-linear", "mr-exp": "MR-exp", "mr-exp+cuda": "MR-exp + CUDA", "pt": "PT",
    "pt+cuda": "PT + CUDA", "ipl": "IPL", "ipl+cuda": "IPL + CUDA", "oprl": "OPRL", "oprl+cuda": "OPRL + CUDA",
    "dppo": "DPPO", "dppo+cuda": "DPPO + CUDA", "random": "Random", "confidence": "Confidence (SURF offline)",
    "uncertainty": "Uncertainty", "bucket_confidence": "Bucket + confidence", "seqrank": "SeqRank", "lire": "LiRE",
    "cuda": "CUDA",
}  # fmt: skip


def method_flags(name: str) -> list[str]:
    """The zoo/train.py flags that select method ``name`` (``parse_method``)."""
    m = parse_method(name)
    flags = ["--algo", m.algo, "--augment", m.augment]
    if m.reward is not None:
        flags += ["--reward", m.reward]
    if m.query != "random":
        flags += ["--query", m.query]
    return flags


class BenchmarkError(ValueError):
    """Bad benchmark input."""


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
        from sb3_pref.zoo_cli import run_state

        return [p for p in sorted(self.folder.glob("*/*_*"), key=_run_number) if p.is_dir() and run_state(p) == "incomplete"]


def _run_number(run_dir: Path) -> int:
    tail = run_dir.name.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else -1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zoo/benchmark.py", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags (``sb3-pref benchmark`` and ``zoo/benchmark.py``)."""
    p.add_argument("--envs", nargs="+", required=True, help="tasks")
    p.add_argument(
        "--methods", nargs="+", default=["mr-linear", "cuda", "confidence", "gt"],
        help=f"of {', '.join(BUILTIN_ORDER)}, or X+<augmentation method> (see parse_method)",
    )  # fmt: skip
    p.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="MODULE",
        help="import MODULE (your augmenters, reward models, algorithms) here and in every run",
    )  # fmt: skip
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--out", type=str, default="benchmark", help="output folder")
    p.add_argument("-n", "--n-timesteps", type=int, default=None, help="IQL gradient steps per run (default: the yml's)")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default=None,
                   help="zoo/train.py --precision for every run (default: the yml's, auto)")
    p.add_argument("--n-jobs", type=int, default=1, help="runs in parallel (local backend)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cpu_count // n_jobs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", type=str, default=None, help="Ray cluster address (default: start or join a local one)")
    p.add_argument("--dataset-dir", type=str, default=None, help="use <dir>/<env>.npz as each task's dataset when it exists")
    p.add_argument("--aggregate-only", action="store_true", help="only aggregate the finished runs")
    p.add_argument("--dry-run", action="store_true", help="print each pending run's command and exit")
    p.add_argument(
        "--no-prepare", action="store_true",
        help="do not collect (or load) each task's default dataset once before the runs start",
    )  # fmt: skip
    p.add_argument("--metric", choices=("auto", "success_rate", "mean_return"), default="auto",
                   help="auto: success_rate where the task defines success, else mean_return")  # fmt: skip
    p.add_argument("--bootstrap-reps", type=int, default=None, metavar="N",
                   help=f"bootstrap repetitions of the statistics (stats.md; default {DEFAULT_BOOTSTRAP_REPS})")  # fmt: skip
    p.add_argument("--challenger", default=None, metavar="METHOD",
                   help="the method whose probability of improvement over each other method stats.md reports "
                        "(default cuda); one of --methods")  # fmt: skip
    p.add_argument("--baseline", default=None, metavar="METHOD",
                   help="the method stats.md's per-task paired differences are taken against (default mr-linear); "
                        "one of --methods")  # fmt: skip
    p.add_argument("--results", type=str, default=None, metavar="CSV",
                   help="aggregate the rows of this results.csv (e.g. a committed one) instead of the runs; implies "
                        "--aggregate-only")  # fmt: skip
    p.add_argument("--publish", type=str, default=None, metavar="DIR",
                   help="as each run finishes, copy its summary.json (and a small evaluations.npz) to "
                        "DIR/runs/<env>/<method>/seed_<s>/ and add its row to DIR/results.csv; runs published there "
                        "are skipped")  # fmt: skip
    p.add_argument("--git-commit", action="store_true",
                   help="with --publish: git add and commit each published run (one commit per run)")  # fmt: skip
    p.add_argument("--start-before", default=None, metavar="TIME",
                   help="start no run at or after TIME (HH:MM: its next occurrence, local time; or an ISO 8601 date "
                        "and time); the runs not started are skipped, so that a session can end with no run cut off "
                        "in a stage that cannot resume")  # fmt: skip
    p.add_argument("--train-args", nargs=argparse.REMAINDER, default=[], help="further zoo/train.py arguments (put last)")


def make_jobs(args: argparse.Namespace) -> list[Job]:
    for name in ("n_jobs", "threads"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise BenchmarkError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    from sb3_pref.registry import load_entry_points, load_plugins

    load_entry_points()
    load_plugins(getattr(args, "imports", None))
    for method in args.methods:
        parse_method(method)
    out = Path(args.out)
    jobs = []
    # Seed-major order: the first finished runs already fill a whole table row by row.
    for seed in args.seeds:
        for env in args.envs:
            for method in args.methods:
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


def parse_start_before(text: str, now: float | None = None) -> float:
    """``--start-before``'s TIME as a Unix time: ``HH:MM`` is its next occurrence after ``now`` (local time), anything
    else an ISO 8601 date and time (local time unless it names a zone)."""
    import datetime as dt

    now_dt = dt.datetime.fromtimestamp(time.time() if now is None else now)
    try:
        clock = dt.datetime.strptime(text, "%H:%M")
    except ValueError:
        try:
            return dt.datetime.fromisoformat(text).timestamp()
        except ValueError:
            raise BenchmarkError(f"--start-before: not a time (HH:MM, or an ISO 8601 date and time): {text!r}") from None
    when = now_dt.replace(hour=clock.hour, minute=clock.minute, second=0, microsecond=0)
    return (when if when > now_dt else when + dt.timedelta(days=1)).timestamp()


def _too_late(start_before: float | None) -> bool:
    return start_before is not None and time.time() >= start_before


def run_job(job: Job, threads: int = 1, start_before: float | None = None) -> dict[str, Any]:
    """Run one zoo/train.py process; its output goes to ``<folder>/train.log``.

    A job another benchmark process has finished or is running (its ``claim.json``) is skipped, so several
    benchmark processes can share one grid; so is every job once the Unix time ``start_before`` has come.
    """
    status = {"env": job.env, "method": job.method, "seed": job.seed, "rc": 0, "seconds": 0.0}
    if job.finished_run() is not None:
        return {**status, "skipped": "finished by another benchmark process"}
    if _too_late(start_before):
        stamp = time.strftime("%Y-%m-%d %H:%M", time.localtime(start_before))
        return {**status, "skipped": f"not started, past --start-before ({stamp})", "not_started": True}
    job.folder.mkdir(parents=True, exist_ok=True)
    if not _claim(job.folder / "claim.json"):
        return {**status, "skipped": f"running in another benchmark process ({job.folder / 'claim.json'})"}
    argv = list(job.argv)
    killed = job.incomplete_runs()
    if killed and _resumable(killed[-1]):  # the latest killed run continues from its last resume point
        argv = ["--resume", str(killed[-1])]
        if "--verbose" in job.argv[:-1]:
            argv += ["--verbose", job.argv[job.argv.index("--verbose") + 1]]
        from sb3_pref.zoo.resume import trust_arguments

        argv += trust_arguments(job.argv)  # the job's own trust flags: a resume never takes them from resume.json
        _say(f"[benchmark] {killed[-1]} was killed; resuming it")
    else:
        for run in killed:  # a killed run's folder without a resume point: kept for inspection, never aggregated
            _say(f"[benchmark] {run} is incomplete (its run was killed); running {job.env} {job.method} "
                 f"seed {job.seed} again")  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    t0 = time.perf_counter()
    try:
        with open(job.folder / "train.log", "a") as log:
            log.write(f"$ {' '.join(TRAIN_COMMAND)} {' '.join(argv)}\n")
            log.flush()
            rc = subprocess.run([*TRAIN_COMMAND, *argv], stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    finally:
        (job.folder / "claim.json").unlink(missing_ok=True)
    return {**status, "rc": rc, "seconds": time.perf_counter() - t0}


def _resumable(run_dir: Path) -> bool:
    """Whether a killed run left a resume point (``zoo/train.py --resume`` continues it)."""
    from sb3_pref.zoo.resume import RESUME_JSON

    return (run_dir / RESUME_JSON).is_file()


def _claim(path: Path) -> bool:
    """Create the claim file; False while a live process on this host holds it (a dead owner's claim is taken over;
    a claim from another host counts as live: delete it by hand if that run died)."""
    me = {"host": socket.gethostname(), "pid": os.getpid()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = json.loads(path.read_text())
            except (OSError, ValueError):
                owner = {}
            if owner.get("host") != me["host"] or _alive(owner.get("pid")):
                return False
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return True
    return False


def _alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, owned by another user
    return True


def prepare_datasets(jobs: list[Job], out: Path) -> None:
    """Collect each pending task's default dataset once (``sb3-pref collect``, cached), so that parallel runs of one
    task do not all collect it; a task whose job passes ``--dataset`` is skipped."""
    envs = list(dict.fromkeys(j.env for j in jobs if j.finished_run() is None and "--dataset" not in j.argv))
    for env in envs:
        log_path = out / "prepare" / f"{env}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        print(f"[benchmark] dataset for {env}: collecting or loading the cache (log: {log_path})", flush=True)
        with open(log_path, "a") as log:
            cmd = [sys.executable, "-m", "sb3_pref.cli", "collect", "--env", env, "--seed", "0", "--no-progress"]
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise BenchmarkError(f"collecting the {env} dataset failed (exit {rc}); see {log_path}")


def run_jobs(
    jobs: list[Job], n_jobs: int = 1, backend: str = "local", ray_address: str | None = None, threads: int | None = None,
    start_before: float | None = None,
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
            refs = [remote.remote(j, threads, start_before) for j in todo]
            for status in ray.get(refs):
                _report(status)
                statuses.append(status)
        finally:
            if started:
                ray.shutdown()
        return statuses
    # Each run is its own process (zoo/train.py); the threads only wait on them.
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, n_jobs)) as pool:
        for status in pool.map(lambda j: run_job(j, threads, start_before), todo):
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


# ---------------------------------------------------------------------------------------------- aggregation
RESULT_COLUMNS = [
    "env", "method", "seed", "success_rate", "mean_return", "std_return", "agreement", "kl", "n_timesteps", "run",
    "reward_pearson",
]  # fmt: skip


def collect_results(jobs: list[Job], published: Path | None = None) -> list[dict[str, Any]]:
    """One row per finished run: summary.json figures plus its learning curve. With ``published`` (a ``--publish``
    folder), a job with no finished run under ``--out`` takes its published copy (``Publisher.folder``) if any."""
    rows = []
    for job in jobs:
        run = job.finished_run()
        if run is None and published is not None:
            copy = Publisher.folder_of(published, job)
            run = copy if (copy / "summary.json").exists() else None
        if run is None:
            continue
        rows.append(run_row(job.env, job.method, job.seed, run))
    return rows


def run_row(env: str, method: str, seed: int, run: Path, name: str | None = None) -> dict[str, Any]:
    """The results row of the run in folder ``run`` (its summary.json, and its curve from evaluations.npz if there);
    ``name``: the "run" column (default: the folder)."""
    summary = json.loads((run / "summary.json").read_text())
    row = {"env": env, "method": method, "seed": seed, "run": str(run) if name is None else name}
    for key in ("success_rate", "mean_return", "std_return", "agreement", "kl", "n_timesteps", "reward_pearson"):
        row[key] = summary.get(key)
    row.update(_curve(run / "evaluations.npz"))
    return row


def _curve(evals: Path) -> dict[str, list[Any]]:
    """``curve_steps``, ``curve_return`` (and ``curve_success``) of an EvalCallback's evaluations.npz, if it exists."""
    out: dict[str, list[Any]] = {}
    if evals.exists():
        with np.load(evals) as npz:
            out["curve_steps"] = npz["timesteps"].tolist()
            out["curve_return"] = npz["results"].mean(axis=1).tolist()
            if "successes" in npz.files and npz["successes"].size:
                out["curve_success"] = npz["successes"].mean(axis=1).tolist()
    return out


def read_results(path: Path, envs: list[str] | None = None, methods: list[str] | None = None,
                 seeds: list[int] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The rows of a results.csv (``--results``) on ``envs`` x ``methods`` x ``seeds`` (None: all), in file order;
    empty cells are None. A row whose "run" folder (relative to the CSV's folder, as ``--publish`` writes it) holds an
    evaluations.npz gets its learning curve."""
    import math

    import pandas as pd

    if not path.is_file():
        raise BenchmarkError(f"--results {path}: no such file")
    frame = pd.read_csv(path)
    missing = [c for c in ("env", "method", "seed") if c not in frame.columns]
    if missing:
        raise BenchmarkError(
            f"--results {path}: no column {', '.join(missing)} (zoo/benchmark.py writes {', '.join(RESULT_COLUMNS)})"
        )
    rows = []
    for record in frame.to_dict("records"):
        row = {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in record.items()}
        row["seed"] = int(row["seed"])
        wanted = [(envs, row["env"]), (methods, row["method"]), (seeds, row["seed"])]
        if any(among and value not in among for among, value in wanted):
            continue
        if isinstance(row.get("run"), str) and row["run"]:
            row.update(_curve(path.parent / row["run"] / "evaluations.npz"))
        rows.append(row)
    return rows


def _metric(rows: list[dict[str, Any]], env: str, choice: str) -> str:
    if choice != "auto":
        return choice
    env_rows = [r for r in rows if r["env"] == env]
    if not env_rows:  # no runs yet: the suite's metric (a MetaWorld task has success)
        from sb3_pref.envs.make import env_suite

        try:
            return "success_rate" if env_suite(env) == "metaworld" else "mean_return"
        except ValueError:
            return "mean_return"
    values = [r["success_rate"] for r in env_rows if r["success_rate"] is not None]
    return "success_rate" if values and not all(np.isnan(v) for v in values) else "mean_return"


def _stats(values: list[float | None]) -> tuple[float, float, int]:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std()), int(v.size)


def aggregate(rows: list[dict[str, Any]], envs: list[str], methods: list[str], metric: str = "auto") -> list[dict[str, Any]]:
    """Per method: mean and std over seeds per task, the average over tasks, and agreement / KL means."""
    table = []
    for method in methods:
        mrows = [r for r in rows if r["method"] == method]
        entry: dict[str, Any] = {"method": method}
        means = []
        for env in envs:
            key = _metric(rows, env, metric)
            mean, std, n = _stats([r[key] for r in mrows if r["env"] == env])
            entry[f"{env}_mean"], entry[f"{env}_std"], entry[f"{env}_n"], entry[f"{env}_metric"] = mean, std, n, key
            means.append(mean)
        finite = [m for m in means if np.isfinite(m)]
        entry["avg"] = float(np.mean(finite)) if len(finite) == len(envs) and finite else float("nan")
        entry["agreement"] = _stats([r["agreement"] for r in mrows])[0]
        entry["kl"] = _stats([r["kl"] for r in mrows])[0]
        table.append(entry)
    return table


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def to_markdown(table: list[dict[str, Any]], envs: list[str]) -> str:
    metrics = {env: (table[0][f"{env}_metric"] if table else "success_rate") for env in envs}
    head = [
        "Method",
        *[f"{env} ({'success' if metrics[env] == 'success_rate' else 'return'})" for env in envs],
        "avg",
        "agreement",
        "KL",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in table:
        digits = {env: 2 if metrics[env] == "success_rate" else 1 for env in envs}
        cells = [LABELS.get(e["method"], e["method"])]
        for env in envs:
            n = e[f"{env}_n"]
            cells.append(
                "-" if n == 0 else f"{_fmt(e[f'{env}_mean'], digits[env])} ± {_fmt(e[f'{env}_std'], digits[env])} (n={n})"
            )
        cells += [_fmt(e["avg"]), _fmt(e["agreement"]), _fmt(e["kl"], 3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
    import pandas as pd

    from sb3_pref.utils import atomic_path
    from sb3_pref.zoo import paper, stats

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


def _curve_stats(curves: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over the runs in ``curves`` at every evaluation step any of them reached: each step's
    statistics are over the runs that evaluated there (runs cut short, or with other steps, are not truncated)."""
    by_step: dict[int, list[float]] = {}
    for r in curves:
        for step, value in zip(r["curve_steps"], r[key], strict=False):
            if value is not None and np.isfinite(value):
                by_step.setdefault(int(step), []).append(float(value))
    steps = np.array(sorted(by_step), dtype=np.int64)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    std = np.array([np.std(by_step[s]) for s in steps])
    return steps, mean, std


def _method_colors(methods: list[str]) -> dict[str, Any]:
    """One colour per method, the same in curves.png and bars.png (matplotlib's default cycle, in table order)."""
    import matplotlib.pyplot as plt

    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}


CURVE_COLUMNS = 4  # task panels per row of curves.png and reward_quality.png; 8 in one row were too wide to read


def _task_panels(n_tasks: int) -> tuple[Any, Any]:
    """A figure with one panel per task, at most ``CURVE_COLUMNS`` per row (the unused panels hidden)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_cols = min(n_tasks, CURVE_COLUMNS)
    n_rows = -(-n_tasks // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.2 * n_cols, 3.4 * n_rows), squeeze=False)
    for ax in axes.flat[n_tasks:]:
        ax.set_visible(False)
    return fig, axes


def _save_task_panels(fig: Any, handles: list[Any], max_columns: int, path: Path) -> None:
    """The legend under the panels (when there is one), then the png, written atomically."""
    import matplotlib.pyplot as plt

    from sb3_pref.utils import atomic_path

    n_rows = fig.axes[0].get_subplotspec().get_gridspec().nrows
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), max_columns), fontsize=8)
    fig.tight_layout(rect=(0, 0.12 / n_rows, 1, 1))
    with atomic_path(path) as tmp:  # a one-panel figure is narrower than its legend: the tight box keeps all of it
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)


def _plot_curves(rows: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> None:
    """Per task: the mean over seeds of the evaluation curve (a marker at every evaluation), +/- one std over seeds
    (shaded), and the final evaluation's mean (a hollow diamond at the run's last step; other episodes)."""
    from matplotlib.lines import Line2D

    colors = _method_colors(methods)
    fig, axes = _task_panels(len(envs))
    shown: list[str] = []
    any_final = False
    for ax, env in zip(axes.flat, envs, strict=False):
        metric = _metric(rows, env, "auto")
        key = "curve_success" if metric == "success_rate" else "curve_return"
        for method in methods:
            mrows = [r for r in rows if r["env"] == env and r["method"] == method]
            curves = [r for r in mrows if r.get(key) and r.get("curve_steps")]
            color = colors[method]
            if curves:
                steps, mean, std = _curve_stats(curves, key)
                ax.plot(steps, mean, marker="o", markersize=4, color=color, label=LABELS.get(method, method))
                ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
                if method not in shown:
                    shown.append(method)
            finals = [(r["n_timesteps"], r[metric]) for r in mrows if r.get("n_timesteps") and r.get(metric) is not None]
            finals = [(t, v) for t, v in finals if np.isfinite(v)]
            if finals and curves:
                ax.plot(max(t for t, _ in finals), np.mean([v for _, v in finals]), marker="D", markersize=6,
                        markerfacecolor="none", markeredgecolor=color, linestyle="none")  # fmt: skip
                any_final = True
        ax.set_title(env)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("success rate" if key == "curve_success" else "return")
        ax.tick_params(labelsize=8)
    handles = [Line2D([], [], color=colors[m], marker="o", markersize=4, label=LABELS.get(m, m)) for m in shown]
    if any_final:
        handles.append(Line2D([], [], color="grey", marker="D", markerfacecolor="none", linestyle="none",
                              label="final evaluation (mean over seeds)"))  # fmt: skip
    _save_task_panels(fig, handles, 5, path)


def _plot_bars(table: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> None:
    """Per task and method: the final evaluation's mean over seeds, +/- one std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_pref.utils import atomic_path

    colors = _method_colors([e["method"] for e in table])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(envs) * max(1, len(methods)) / 2), 3.6))
    width = 0.8 / max(1, len(table))
    x = np.arange(len(envs))
    for i, e in enumerate(table):
        means = np.nan_to_num([e[f"{env}_mean"] for env in envs])
        stds = np.nan_to_num([e[f"{env}_std"] for env in envs])
        ax.bar(
            x + (i - (len(table) - 1) / 2) * width,
            means,
            width,
            yerr=stds,
            capsize=2,
            color=colors[e["method"]],
            label=LABELS.get(e["method"], e["method"]),
        )
    metrics = {e[f"{env}_metric"] for e in table for env in envs}
    names = {"success_rate": "final success rate", "mean_return": "final return"}
    ax.set_xticks(x, envs)
    ax.set_ylabel(" / ".join(names.get(m, m) for m in sorted(metrics, reverse=True)) or "final success rate / return")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _plot_reward_quality(rows: list[dict[str, Any]], envs: list[str], methods: list[str], path: Path) -> bool:
    """Per task, one point per run: the learned reward's Pearson correlation with GT over the dataset (x) against
    the run's final success rate or return (y), one colour per method; GT's runs (no learned reward) as a dashed
    line at their mean. False (nothing written) when no run has a ``reward_pearson``."""
    def pearson(r: dict[str, Any]) -> float | None:
        value = r.get("reward_pearson")
        return float(value) if value is not None and np.isfinite(float(value)) else None

    if not any(pearson(r) is not None for r in rows if r["env"] in envs):
        return False
    from matplotlib.lines import Line2D

    colors = _method_colors(methods)
    fig, axes = _task_panels(len(envs))
    shown: list[str] = []
    for ax, env in zip(axes.flat, envs, strict=False):
        metric = _metric(rows, env, "auto")
        task = [r for r in rows if r["env"] == env and r.get(metric) is not None and np.isfinite(r[metric])]
        for method in methods:
            points = [(pearson(r), r[metric]) for r in task if r["method"] == method and pearson(r) is not None]
            if points:
                xs, ys = zip(*points, strict=True)
                ax.plot(xs, ys, marker="o", linestyle="none", color=colors[method], label=LABELS.get(method, method))
                if method not in shown:
                    shown.append(method)
        gt = [r[metric] for r in task if r["method"] == "gt"]
        if gt:
            ax.axhline(float(np.mean(gt)), color="grey", linestyle="--", lw=1)
        ax.set_title(env)
        ax.set_xlabel("reward Pearson with GT")
        ax.set_ylabel("success rate" if metric == "success_rate" else "return")
        if metric == "success_rate":
            ax.set_ylim(-0.05, 1.05)
        ax.tick_params(labelsize=8)
    handles = [Line2D([], [], color=colors[m], marker="o", linestyle="none", label=LABELS.get(m, m)) for m in shown]
    handles.append(Line2D([], [], color="grey", linestyle="--", label="Ground Truth (mean over seeds)"))
    _save_task_panels(fig, handles, 6, path)
    return True


# ------------------------------------------------------------------------------------------------ publishing
PUBLISH_NPZ_MAX_BYTES = 1_000_000  # a larger evaluations.npz stays in the run folder only


class Publisher:
    """``--publish DIR [--git-commit]``: each finished run's summary.json (and its evaluations.npz up to
    ``PUBLISH_NPZ_MAX_BYTES``) copied to ``DIR/runs/<env>/<method>/seed_<s>/``, its row appended to
    ``DIR/results.csv`` and, with ``git_commit``, those files committed (``git add`` then ``git commit -- <paths>``, so
    nothing else staged goes into the commit; one commit per run). A job whose summary.json is in DIR is done: a
    grid restarted on any machine from a checkout of DIR skips it.

    ``publish`` runs in the benchmark's own process as each job completes; a thread lock and a file lock (per DIR, in
    the temporary folder) serialize it across the threads and the benchmark processes of this host.
    """

    def __init__(self, root: Path, git_commit: bool = False, npz_max_bytes: int = PUBLISH_NPZ_MAX_BYTES):
        import threading

        self.root, self.git_commit, self.npz_max_bytes = Path(root), git_commit, npz_max_bytes
        self._lock = threading.Lock()

    @staticmethod
    def folder_of(root: Path, job: Job) -> Path:
        return Path(root) / "runs" / job.env / job.method / f"seed_{job.seed}"

    def folder(self, job: Job) -> Path:
        return self.folder_of(self.root, job)

    def published(self, job: Job) -> bool:
        return (self.folder(job) / "summary.json").is_file()

    def start(self, jobs: list[Job]) -> list[Job]:
        """Check git (with ``git_commit``), publish what finished but is not published yet (runs of an interrupted
        grid, or of one without --publish), commit what an interrupted benchmark published but did not commit; the
        jobs still to run."""
        self.root.mkdir(parents=True, exist_ok=True)
        dirty = False
        if self.git_commit:
            if self._git("rev-parse", "--is-inside-work-tree").returncode != 0:
                raise BenchmarkError(f"--git-commit: {self.root} is not in a git working tree")
            if self._git("var", "GIT_COMMITTER_IDENT").returncode != 0:
                raise BenchmarkError("--git-commit: git has no user.name / user.email (git config user.email ...)")
            status = self._git("status", "--porcelain", "--untracked-files=all", "--", "runs", "results.csv")
            dirty = bool(status.stdout.strip())
        for job in jobs:
            if job.finished_run() is not None and not self.published(job):
                self.publish(job)
            elif dirty and self.published(job):
                self.publish(job)  # published before an interruption, perhaps not committed: commits what is not
        return [j for j in jobs if not self.published(j)]

    def publish(self, job: Job) -> bool:
        """Publish ``job``'s finished run (a published one: only its missing row and commit); False if it has none."""
        import shutil

        from sb3_pref.utils import atomic_path

        with self._lock, self._file_lock():
            dest = self.folder(job)
            if not self.published(job):
                run = job.finished_run()
                if run is None:
                    return False
                dest.mkdir(parents=True, exist_ok=True)
                evals = run / "evaluations.npz"
                if evals.is_file() and evals.stat().st_size <= self.npz_max_bytes:
                    with atomic_path(dest / "evaluations.npz") as tmp:
                        shutil.copyfile(evals, tmp)
                with atomic_path(dest / "summary.json") as tmp:  # last: it marks the run published
                    shutil.copyfile(run / "summary.json", tmp)
            relative = dest.relative_to(self.root).as_posix()
            self._add_row(run_row(job.env, job.method, job.seed, dest, name=relative))
            if self.git_commit:
                self._commit(job, [relative, "results.csv"])
        print(f"[benchmark] {job.env} {job.method} seed {job.seed}: published in {dest}", flush=True)
        return True

    def _add_row(self, row: dict[str, Any]) -> None:
        """Append ``row`` to DIR/results.csv unless a row of its env, method and seed is there."""
        import csv
        import io

        import pandas as pd

        from sb3_pref.utils import atomic_path

        path = self.root / "results.csv"
        text = path.read_text() if path.is_file() else ""
        have = {(r.get("env"), r.get("method"), r.get("seed")) for r in csv.DictReader(io.StringIO(text))}
        if (row["env"], row["method"], str(row["seed"])) in have:
            return
        if text and next(csv.reader([text.splitlines()[0]])) != RESULT_COLUMNS:  # written with older columns
            old = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
            text = old.reindex(columns=RESULT_COLUMNS, fill_value="").to_csv(index=False, lineterminator="\n")
        flat = {k: v for k, v in row.items() if not k.startswith("curve_")}
        line = pd.DataFrame([flat], columns=RESULT_COLUMNS).to_csv(index=False, header=not text, lineterminator="\n")
        if text and not text.endswith("\n"):
            text += "\n"
        with atomic_path(path) as tmp:
            tmp.write_text(text + line)

    def _git(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=self.root, capture_output=True, text=True)

    def _commit(self, job: Job, paths: list[str]) -> None:
        add = self._git("add", "--", *paths)
        if add.returncode == 0 and self._git("diff", "--cached", "--quiet", "--", *paths).returncode == 0:
            return  # committed before
        done = add if add.returncode else self._git(
            "commit", "-q", "-m", f"benchmark: {job.env} {job.method} seed {job.seed}", "--", *paths
        )  # fmt: skip
        if done.returncode:
            print(f"[benchmark] WARNING: git could not commit {job.env} {job.method} seed {job.seed} "
                  f"({(done.stderr or done.stdout).strip()}); the next start commits it", flush=True)  # fmt: skip

    def _file_lock(self) -> Any:
        import contextlib
        import hashlib
        import tempfile

        try:
            import fcntl
        except ImportError:  # not POSIX: the thread lock only
            return contextlib.nullcontext()
        key = hashlib.sha1(str(self.root.resolve()).encode()).hexdigest()[:16]
        path = Path(tempfile.gettempdir()) / f"sb3-pref-publish-{key}.lock"

        @contextlib.contextmanager
        def locked() -> Any:
            with open(path, "a") as f:
                fcntl.flock(f, fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(f, fcntl.LOCK_UN)

        return locked()


def run_jobs_published(
    jobs: list[Job], publisher: Publisher, n_jobs: int = 1, backend: str = "local", ray_address: str | None = None,
    threads: int | None = None, start_before: float | None = None,
) -> list[dict[str, Any]]:
    """``run_jobs`` for ``--publish``: the same runs, each published (``Publisher.publish``) in this process as soon as
    it finishes, in the order the runs finish; returns one status dict per job run."""
    todo = [j for j in jobs if j.finished_run() is None]
    print(f"[benchmark] {len(todo)} runs to run ({backend}, {n_jobs} at a time), each published in {publisher.root} "
          "as it finishes", flush=True)  # fmt: skip
    if not todo:
        return []
    threads = threads or max(1, (os.cpu_count() or 1) // max(1, n_jobs))
    statuses: list[dict[str, Any]] = []

    def finished(job: Job, status: dict[str, Any]) -> None:
        _report(status)
        statuses.append(status)
        if status["rc"] == 0 and not status.get("not_started"):  # also a run another benchmark process finished
            try:
                publisher.publish(job)
            except (OSError, ValueError, subprocess.SubprocessError) as exc:
                print(f"[benchmark] WARNING: publishing {job.env} {job.method} seed {job.seed} failed ({exc}); the "
                      "next start publishes it", flush=True)  # fmt: skip

    if backend == "ray":
        ray = _require_ray()
        started = not ray.is_initialized()
        if started:  # as run_jobs does
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(address=ray_address, include_dashboard=False, log_to_driver=False)
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        try:
            remote = ray.remote(num_cpus=threads)(run_job)
            pending = {remote.remote(j, threads, start_before): j for j in todo}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    finished(pending.pop(ref), ray.get(ref))
        finally:
            if started:
                ray.shutdown()
        return statuses
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, n_jobs)) as pool:
        futures = {pool.submit(run_job, j, threads, start_before): j for j in todo}
        for future in concurrent.futures.as_completed(futures):
            finished(futures[future], future.result())
    return statuses


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    results = getattr(args, "results", None)
    publisher = Publisher(Path(args.publish), args.git_commit) if getattr(args, "publish", None) else None
    reps = getattr(args, "bootstrap_reps", None)
    rows: list[dict[str, Any]] | None = None
    try:
        if getattr(args, "git_commit", False) and publisher is None:
            raise BenchmarkError("--git-commit needs --publish DIR")
        if reps is not None and reps < 1:
            raise BenchmarkError(f"--bootstrap-reps must be >= 1, got {reps}")
        start_before = parse_start_before(args.start_before) if getattr(args, "start_before", None) else None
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
                done = job.finished_run() is not None or (publisher is not None and publisher.published(job))
                state = "done" if done else "pending"
                killed = job.incomplete_runs() if state == "pending" else []
                if killed and _resumable(killed[-1]):
                    note = f"  (resumes the killed run {killed[-1]})"
                else:
                    note = f"  (rerun: {len(killed)} killed run folder(s), e.g. {killed[-1]})" if killed else ""
                print(f"[{state}] {' '.join(TRAIN_COMMAND)} {' '.join(job.argv)}{note}")
            return 0
        elif args.backend == "ray" and not args.aggregate_only:
            _require_ray()
        if results is None and not args.aggregate_only:
            if publisher is not None:
                todo = publisher.start(jobs)
                print(f"[benchmark] {len(jobs)} runs: {len(jobs) - len(todo)} published in {publisher.root}", flush=True)
            else:
                todo = jobs
            if todo and _too_late(start_before):  # nothing would start: no dataset to prepare either
                print(f"[benchmark] past --start-before {args.start_before}: no run started", flush=True)
                statuses = []
            else:
                if not args.no_prepare:
                    prepare_datasets(todo, Path(args.out))
                if publisher is not None:
                    statuses = run_jobs_published(todo, publisher, args.n_jobs, args.backend, args.ray_address,
                                                  args.threads, start_before)  # fmt: skip
                else:
                    statuses = run_jobs(jobs, args.n_jobs, args.backend, args.ray_address, args.threads, start_before)
            failed = [s for s in statuses if s["rc"] != 0]
            if failed:
                print(f"[benchmark] {len(failed)} run(s) failed; rerun the same command to retry them", flush=True)
    except BenchmarkError as exc:
        print(f"zoo/benchmark.py: error: {exc}", file=sys.stderr)
        return 2
    if rows is None:
        rows = collect_results(jobs, publisher.root if publisher is not None else None)
    methods = [m for m in method_names() if m in args.methods]  # the paper's row order, whatever order the jobs ran in
    methods += [m for m in args.methods if m not in methods]
    paths = write_outputs(Path(args.out), rows, list(args.envs), methods, args.metric, reps,
                          getattr(args, "challenger", None), getattr(args, "baseline", None))  # fmt: skip
    print(f"[benchmark] {len(rows)}/{len(jobs)} runs finished; table: {paths['table.md']}", flush=True)
    if "stats.md" in paths:
        print(f"[benchmark] statistics: {paths['stats.md']}", flush=True)
    print(paths["table.md"].read_text(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
