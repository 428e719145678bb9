"""benchmarks/checks/publish_runs.py: this repository's bookkeeping of grid runs (publish, then restore on a fresh
machine so that the grid skips them)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("publish_runs", ROOT / "benchmarks" / "checks" / "publish_runs.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _finished(out: Path, env: str, method: str, seed: int, success: float) -> Path:
    run = out / "runs" / env / method / f"seed_{seed}" / "iql" / f"{env}_1"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"success_rate": success, "mean_return": 10.0, "n_timesteps": 50}))
    np.savez(run / "evaluations.npz", timesteps=np.array([25, 50]), results=np.ones((2, 3)), successes=np.ones((2, 3)))
    return run


def test_publish_then_restore_makes_the_grid_skip_the_runs(tmp_path):
    from sb3_pref.zoo.benchmark import Job
    from sb3_pref.zoo.results import read_results

    script = _script()
    out, docs = tmp_path / "logs", tmp_path / "docs"
    _finished(out, "point-reach", "cuda", 0, 0.5)
    _finished(out, "point-reach", "mr-linear", 0, 0.25)
    (out / "runs" / "point-reach" / "gt" / "seed_0" / "iql" / "point-reach_1").mkdir(parents=True)  # not finished
    assert script.main(["publish", "--out", str(out), "--to", str(docs)]) == 0
    rows = read_results(docs / "results.csv")
    assert sorted((r["method"], r["success_rate"]) for r in rows) == [("cuda", 0.5), ("mr-linear", 0.25)]
    assert (docs / "runs" / "point-reach" / "cuda" / "seed_0" / "evaluations.npz").is_file()
    assert script.publish(out, docs, git_commit=False) == 0  # published once
    fresh = tmp_path / "fresh"
    assert script.main(["restore", "--from", str(docs), "--out", str(fresh)]) == 0
    job = Job("point-reach", "cuda", 0, fresh / "runs" / "point-reach" / "cuda" / "seed_0", ())
    assert job.finished_run() is not None
    assert json.loads((job.finished_run() / "summary.json").read_text())["success_rate"] == 0.5
    assert Job("point-reach", "gt", 0, fresh / "runs" / "point-reach" / "gt" / "seed_0", ()).finished_run() is None


def test_restore_from_a_folder_without_runs_fails_in_one_line(tmp_path, capsys):
    assert _script().main(["restore", "--from", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"publish_runs.py: error: {tmp_path} holds no published runs (runs/)\n"


def test_git_commit_waits_for_another_git_process_to_release_the_index_lock(tmp_path):
    import subprocess
    import threading

    script = _script()
    repo = tmp_path / "repo"
    repo.mkdir()
    for args in (["init", "-q"], ["config", "user.email", "t@t"], ["config", "user.name", "t"]):
        subprocess.run(["git", *args], cwd=repo, check=True)
    (repo / "other.txt").write_text("someone else's staged work\n")
    subprocess.run(["git", "add", "other.txt"], cwd=repo, check=True)
    out, docs = tmp_path / "logs", repo / "docs"
    _finished(out, "point-reach", "cuda", 0, 0.5)
    lock = repo / ".git" / "index.lock"
    lock.write_text("")  # a commit beside holds the index
    threading.Timer(1.0, lock.unlink).start()
    assert script.publish(out, docs, git_commit=True) == 1
    log = subprocess.run(["git", "log", "--name-only", "--format=%s"], cwd=repo, capture_output=True, text=True).stdout
    assert log.splitlines()[0] == "benchmark: point-reach cuda seed 0"
    assert "docs/results.csv" in log and "other.txt" not in log  # only the run's files, the staged work left alone


def test_lire_scripts_refuse_bad_arguments_in_one_line(tmp_path):
    import subprocess

    def run(script: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", str(ROOT / "benchmarks" / "checks" / script), *args], capture_output=True,
                              text=True)  # fmt: skip

    usages = (("lire_grid.sh", "[--pair-set K] [--jobs N] DIR OUT [SEED ...]"), ("lire_buffers.sh", "DIR TASK [TASK ...]"))
    for script, usage in usages:
        done = run(script, str(tmp_path))
        assert done.returncode == 2 and done.stderr == f"usage: bash benchmarks/checks/{script} {usage}\n"
    (tmp_path / "buffers").mkdir()
    (tmp_path / "buffers" / "box-close.run.npz").write_bytes(b"")  # a run still being cut is not a buffer
    done = run("lire_grid.sh", str(tmp_path / "buffers"), str(tmp_path / "out"))
    no_buffer = f"lire_grid.sh: error: {tmp_path / 'buffers'} holds no buffer (<task>.npz)\n"
    assert done.returncode == 2 and done.stderr == no_buffer
    (tmp_path / "buffers" / "dial-turn.npz").write_bytes(b"")  # no label-draw task
    done = run("lire_grid.sh", "--pair-set", "1", str(tmp_path / "buffers"), str(tmp_path / "out"))
    assert done.returncode == 2 and done.stderr == (f"lire_grid.sh: error: {tmp_path / 'buffers'} holds no buffer of "
                                                    "button-press-topdown or sweep-into (<task>.npz)\n")  # fmt: skip
    for bad in ("0", "x"):
        done = run("lire_grid.sh", "--pair-set", bad, str(tmp_path / "buffers"), str(tmp_path / "out"))
        assert done.returncode == 2 and done.stderr == ("lire_grid.sh: error: --pair-set takes a positive integer "
                                                        f"(0 is the grid's own pair set), got '{bad}'\n")  # fmt: skip
    for args in (("0", str(tmp_path / "buffers"), str(tmp_path / "out")), ("two", str(tmp_path / "buffers")), ()):
        done = run("lire_grid.sh", "--jobs", *args)
        got = args[0] if args else ""
        assert done.returncode == 2 and done.stderr == f"lire_grid.sh: error: --jobs takes a positive integer, got '{got}'\n"
    assert not (tmp_path / "out").exists()
