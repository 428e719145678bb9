"""benchmarks/checks/publish_runs.py: this repository's bookkeeping of grid runs (publish, then restore on a fresh
machine so that the grid skips them)."""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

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

    usages = (
        ("lire_grid.sh", "[--pair-set K] [--jobs N] [--follow] DIR OUT [SEED ...]"),
        ("lire_buffers.sh", "[--jobs N] [--collect] DIR TASK [TASK ...]"),
    )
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


def _run_buffers(*args: str, path: str | None = None, **env_vars: str):
    import os
    import subprocess

    # the repository's own packs (benchmarks/results/lire_runs) stay out unless a test names a folder of its own
    env = {**os.environ, "LIRE_RUNS_DIR": os.path.join(os.devnull, "no-packs"), **env_vars}
    if path:
        env["PATH"] = f"{path}{os.pathsep}{os.environ['PATH']}"
    return subprocess.run(["bash", str(ROOT / "benchmarks" / "checks" / "lire_buffers.sh"), *args], capture_output=True,
                          text=True, env=env)  # fmt: skip


def test_lire_buffers_refuses_a_bad_job_count_or_task_before_it_starts_anything(tmp_path):
    out = tmp_path / "buffers"
    for args, got in ((("--jobs", "0", str(out), "sweep"), "0"), (("--jobs", "x", str(out), "sweep"), "x"), (("--jobs",), "")):
        done = _run_buffers(*args)
        assert done.returncode == 2
        assert done.stderr == f"lire_buffers.sh: error: --jobs takes a positive integer, got '{got}'\n"
    done = _run_buffers(str(out), "sweep", "box-close-v3")  # the name of the buffer is the grid's task: exact names
    assert done.returncode == 2 and done.stderr == (
        "lire_buffers.sh: error: LiRE's protocol has no task 'box-close-v3'; its tasks: box-close, button-press-topdown, "
        "button-press-topdown-wall, dial-turn, drawer-open, lever-pull, sweep-into, sweep\n")  # fmt: skip
    assert not out.exists()


def test_lire_buffers_skips_finished_and_locked_tasks_and_names_a_failed_one(tmp_path):
    import fcntl

    out = tmp_path / "buffers"
    out.mkdir()
    (out / "drawer-open.npz").write_bytes(b"")  # finished, its action record written
    (tmp_path / "actions").mkdir()
    (tmp_path / "actions" / "drawer-open.npz").write_bytes(b"")
    fake = tmp_path / "bin"  # a collection that fails at once, in place of sb3-pref
    fake.mkdir()
    (fake / "sb3-pref").write_text("#!/usr/bin/env bash\necho \"sb3-pref $*\"\necho 'boom: no such thing' >&2\nexit 3\n")
    (fake / "sb3-pref").chmod(0o755)
    autogroup = Path("/proc/self/autogroup")
    before = autogroup.read_text() if autogroup.exists() else None
    with open(out / "sweep.lock", "w") as lock:  # another invocation collects sweep
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = _run_buffers("--jobs", "2", str(out), "drawer-open", "sweep", "dial-turn", path=str(fake),
                            LIRE_ACTIONS_DIR=str(tmp_path / "actions"))  # fmt: skip
    # the script lowers only a session of its own (setsid): the test runner's, which started it, keeps its weight
    assert (autogroup.read_text() if autogroup.exists() else None) == before
    assert done.returncode == 1
    lines = sorted(done.stdout.splitlines())
    assert lines == [f"lire_buffers.sh: drawer-open: {out / 'drawer-open.npz'}",
                     "lire_buffers.sh: sweep: another invocation is collecting it (skipped)"]  # fmt: skip
    assert done.stderr == (f"lire_buffers.sh: dial-turn: failed (the end of {out / 'dial-turn.log'}):\n"
                           "sb3-pref collect --env dial-turn --lire --cut success50 --seed 0 "
                           f"--out {out / 'dial-turn.npz'}\nboom: no such thing\n")  # fmt: skip
    assert not (out / "dial-turn.npz").exists() and not (out / "sweep.log").exists()


def test_lire_grid_following_a_collection_takes_a_landed_task_from_the_first_seed(tmp_path):
    import os
    import subprocess

    buffers, fake = tmp_path / "buffers", tmp_path / "bin"
    buffers.mkdir()
    fake.mkdir()
    (buffers / "box-close.npz").write_bytes(b"")
    # a collection of dial-turn holds its lock until the grid's second pass has begun
    holder = subprocess.Popen(["flock", "-x", str(buffers / "dial-turn.lock"), "-c",
                               f"while [ ! -f {tmp_path / 'done'} ]; do sleep 0.05; done"])  # fmt: skip
    for _ in range(100):  # until the holder has the lock
        if subprocess.run(["flock", "-n", str(buffers / "dial-turn.lock"), "true"]).returncode:
            break
        time.sleep(0.05)
    # in place of python: logs each call; its first grid call lands dial-turn's buffer, its second ends the collection
    (fake / "python").write_text(f"""#!/usr/bin/env bash
echo "$*" >> {tmp_path / 'calls'}
if [[ $1 == zoo/benchmark.py ]]; then
    if [[ -f {buffers / 'dial-turn.npz'} ]]; then : > {tmp_path / 'done'}; else : > {buffers / 'dial-turn.npz'}; fi
fi
""")
    (fake / "python").chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}", "LIRE_GRID_POLL": "0.1"}
    done = subprocess.run(["bash", str(ROOT / "benchmarks" / "checks" / "lire_grid.sh"), "--follow", str(buffers),
                           str(tmp_path / "out"), "0", "1"], capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
    holder.wait(timeout=10)
    assert done.returncode == 0, done.stderr
    grids = []
    for call in (tmp_path / "calls").read_text().splitlines():
        words = call.split()
        if words[0] == "zoo/benchmark.py":
            envs = words[words.index("--envs") + 1 : words.index("--methods")]
            seeds = words[words.index("--seeds") + 1 : words.index("--n-jobs")]
            grids.append((" ".join(envs), " ".join(seeds)))
    # seed 0 on box-close; dial-turn lands: seed 0 again on both (box-close's runs skipped), then seed 1 on both
    assert grids == [("box-close", "0"), ("box-close dial-turn", "0"), ("box-close dial-turn", "1")]


def test_lire_buffers_in_a_session_of_its_own_runs_below_the_terminal_and_above_the_grid(tmp_path):
    import os
    import subprocess

    if not Path("/proc/self/autogroup").exists():
        pytest.skip("no autogroup scheduling on this kernel")
    out = tmp_path / "buffers"
    fake = tmp_path / "bin"  # in place of sb3-pref: says which autogroup the collection runs in, then fails
    fake.mkdir()
    (fake / "sb3-pref").write_text("#!/usr/bin/env bash\ncat /proc/self/autogroup\nexit 3\n")
    (fake / "sb3-pref").chmod(0o755)
    env = {**os.environ, "LIRE_RUNS_DIR": os.path.join(os.devnull, "no-packs"),
           "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}  # fmt: skip
    script = str(ROOT / "benchmarks" / "checks" / "lire_buffers.sh")
    done = subprocess.run(["bash", script, str(out), "dial-turn"], capture_output=True, text=True, env=env,
                          start_new_session=True)  # as setsid starts it
    assert done.returncode == 1
    assert (out / "dial-turn.log").read_text().split()[-2:] == ["nice", "10"]  # the grid's session takes 19
    done = subprocess.run(["bash", script, str(out), "dial-turn"], capture_output=True, text=True, env=env)
    assert done.returncode == 1  # started from the test runner's session: it runs in that one, left as it was
    assert (out / "dial-turn.log").read_text() == Path("/proc/self/autogroup").read_text()


def test_lire_buffers_replays_a_committed_action_record_and_records_a_finished_buffers(tmp_path):
    import csv

    from sb3_pref.data import OfflineDataset
    from sb3_pref.data.collect import collect_dataset

    buffers, actions, table = tmp_path / "buffers", tmp_path / "actions", tmp_path / "lire_buffers.csv"
    buffers.mkdir()
    made = collect_dataset("drawer-open", "policy", n_episodes=2, seed=0, out=buffers / "drawer-open.npz",
                           progress=False, verbose=False, env_kwargs={"max_episode_steps": 20})  # fmt: skip
    env = {"LIRE_ACTIONS_DIR": str(actions), "LIRE_BUFFERS_CSV": str(table)}

    def write_row(fingerprint: str) -> None:
        with open(table, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["env", "seed", "runs", "cut", "fingerprint", "cut50_fingerprint"])
            w.writeheader()
            w.writerow({"env": "drawer-open", "seed": "0", "runs": "1", "cut": "success50", "fingerprint": fingerprint,
                        "cut50_fingerprint": ""})  # fmt: skip

    write_row("0" * 20)  # a finished buffer of other bytes than the CSV's row: no record from it
    done = _run_buffers(str(buffers), "drawer-open", **env)
    assert done.returncode == 1 and not actions.exists()
    assert done.stderr == (f"lire_buffers.sh: drawer-open: {buffers / 'drawer-open.npz'} is not the buffer of {table}'s "
                           "row; no action record written\n")  # fmt: skip
    write_row(made.fingerprint())
    done = _run_buffers(str(buffers), "drawer-open", **env)
    assert (done.returncode, done.stdout) == (0, f"lire_buffers.sh: drawer-open: {buffers / 'drawer-open.npz'}\n")
    assert (actions / "drawer-open.npz").is_file()
    (buffers / "drawer-open.npz").unlink()  # a fresh machine: the buffer rebuilt from the record, then checked
    done = _run_buffers(str(buffers), "drawer-open", **env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [f"drawer-open seed 0: fingerprint {made.fingerprint()} matches",
                                        f"lire_buffers.sh: drawer-open: {buffers / 'drawer-open.npz'} (replayed from "
                                        f"{actions / 'drawer-open.npz'})"]  # fmt: skip
    rebuilt = OfflineDataset.load(buffers / "drawer-open.npz")
    assert rebuilt.fingerprint() == made.fingerprint()
    np.testing.assert_array_equal(rebuilt.observations, made.observations)


def test_a_packed_collection_is_committed_and_continues_on_a_fresh_machine(tmp_path, monkeypatch):
    import shutil
    import subprocess

    from sb3_pref.data.collect import checkpoint, collect_dataset, portable

    script = _script()
    repo = tmp_path / "repo"
    repo.mkdir()
    for args in (["init", "-q"], ["config", "user.email", "t@t"], ["config", "user.name", "t"]):
        subprocess.run(["git", *args], cwd=repo, check=True)
    buffers, packs = tmp_path / "buffers", repo / "lire_runs"
    real_save = checkpoint.save

    def save_then_die(folder, settings, model, *a, **k):
        real_save(folder, settings, model, *a, **k)
        raise KeyboardInterrupt  # the machine went right after its first checkpoint

    monkeypatch.setattr(checkpoint, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):  # lire_buffers.sh's layout: DIR/<task>.run.npz, DIR/<task>.run.ckpt
        collect_dataset("button-press-topdown", "sac", n_steps=200, seed=1, out=buffers / "button-press-topdown.run.npz",
                        progress=False, verbose=False, checkpoint_every=100, env_kwargs={"max_episode_steps": 50},
                        sac_kwargs={"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 32, "learning_starts": 20})
    monkeypatch.setattr(checkpoint, "save", real_save)
    assert script.pack(buffers, packs, git_commit=True, tasks=["sweep"]) == 0 and not packs.exists()
    assert script.main(["pack", "--dir", str(buffers), "--to", str(packs), "--git-commit"]) == 0
    assert script.pack(buffers, packs, git_commit=True) == 0  # packed at this step already
    log = subprocess.run(["git", "log", "--name-only", "--format=%s"], cwd=repo, capture_output=True, text=True).stdout
    assert log.splitlines()[0] == "lire_runs: button-press-topdown's collection packed at step 100"
    assert "lire_runs/button-press-topdown/manifest.json" in log and "lire_runs/button-press-topdown/weights.pt" in log
    shutil.rmtree(buffers)  # a fresh machine: lire_buffers.sh unpacks the committed pack, then collects from it
    real = shutil.which("sb3-pref")
    fake = tmp_path / "bin"  # the real unpack; a collection that stops at once, in place of hours of SAC
    fake.mkdir()
    (fake / "sb3-pref").write_text(f"#!/usr/bin/env bash\nif [[ $1 == actions ]]; then exec {real} \"$@\"; fi\n"
                                   "echo 'collect: stopped' >&2\nexit 3\n")  # fmt: skip
    (fake / "sb3-pref").chmod(0o755)
    done = _run_buffers(str(buffers), "button-press-topdown", path=str(fake), LIRE_RUNS_DIR=str(packs),
                        LIRE_ACTIONS_DIR=str(tmp_path / "actions"))  # fmt: skip
    assert done.returncode == 1 and "button-press-topdown: failed" in done.stderr
    pointer = json.loads((buffers / "button-press-topdown.run.ckpt" / "latest.json").read_text())
    assert pointer["step"] == 100 and pointer["settings"] == portable.read_manifest(packs / "button-press-topdown")["settings"]


def test_lire_grid_follow_waits_while_a_collection_runs_and_ends_when_none_is_left(tmp_path):
    import fcntl
    import os
    import subprocess
    import time

    buffers, out = tmp_path / "buffers", tmp_path / "out"
    buffers.mkdir()
    (buffers / "sweep.run.npz").write_bytes(b"")  # a run still being cut is not a buffer
    cmd = ["bash", str(ROOT / "benchmarks" / "checks" / "lire_grid.sh"), "--follow", str(buffers), str(out)]
    with open(buffers / "sweep.lock", "w") as lock:  # lire_buffers.sh collecting sweep
        fcntl.flock(lock, fcntl.LOCK_EX)
        grid = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=dict(os.environ, LIRE_GRID_POLL="0.2"))  # fmt: skip
        time.sleep(2.0)
        assert grid.poll() is None  # still waiting for the first buffer
    _, stderr = grid.communicate(timeout=30)  # the collection gave up its lock without a buffer
    assert grid.returncode == 2 and stderr == (f"lire_grid.sh: error: {buffers} holds no buffer (<task>.npz), and no "
                                               f"collection is left (no {buffers}/<task>.lock held)\n")  # fmt: skip
    assert not out.exists()


def test_arithmetic_probe_refuses_bad_arguments_and_records_one_row_a_pin_set(tmp_path):
    import csv
    import os
    import subprocess

    out = tmp_path / "probe.csv"
    env = {**os.environ, "ARITHMETIC_PROBE_CSV": str(out)}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", str(ROOT / "benchmarks" / "checks" / "arithmetic_probe.sh"), *args],
                              capture_output=True, text=True, env=env, timeout=600)  # fmt: skip

    bad = run("avx2", "avx512")
    assert (bad.returncode, bad.stderr) == (2, "arithmetic_probe.sh: error: unknown pin set 'avx512' (none, avx2, compatible)\n")
    bad = run("--steps", "0")
    assert (bad.returncode, bad.stderr) == (2, "arithmetic_probe.sh: error: --steps takes a positive integer, got '0'\n")
    assert not out.exists()  # refused before anything ran
    done = run("--steps", "60", "avx2", "avx2")
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(out.open()))
    assert [r["pin_set"] for r in rows] == ["avx2", "avx2"] and {r["steps"] for r in rows} == {"60"}
    assert rows[0]["fingerprint"] == rows[1]["fingerprint"]  # a pin set's collection is a function of its seed
    assert "MKL_CBWR=AVX2" in rows[0]["arithmetic"] and "DIFFERENT" not in done.stdout
    assert done.stdout.splitlines()[1].startswith(f"      avx2: {rows[0]['fingerprint']} in ")
