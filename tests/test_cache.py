"""Crash leftovers: damaged and half-written cache entries are recomputed (with a warning), stale temp files are
removed, and a killed run's folder is marked incomplete (and the benchmark treats it so)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.pipeline.cache import clean_cache, fingerprint_dataset, fit_cached
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import atomic_path, remove_stale_temps
from sb3_pref.zoo.run_folder import RUNNING, run_state

SEG = 10


@pytest.fixture
def labeled():
    ds = make_point_dataset(20, seed=0)
    return ScriptedTeacher(segment_length=SEG).sample(ds, 20, SEG, seed=0)


def _fit(labeled, root):
    kwargs = {"kind": "exp", "n_members": 2, "n_epochs": 1, "random_state": 0}
    return fit_cached("score", RewardEnsemble, kwargs, labeled, fingerprint_dataset(labeled.dataset), True, root)


def test_damaged_model_entry_is_recomputed_with_a_warning(labeled, tmp_path):
    model, first = _fit(labeled, tmp_path)
    card = json.loads(first.path.with_suffix(".json").read_text())
    assert set(card["sha256"]) == {first.path.name} and card["n_pairs"] == 20
    assert _fit(labeled, tmp_path)[1].hit  # intact: a hit
    data = first.path.read_bytes()
    first.path.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk
    with pytest.warns(UserWarning, match=r"damaged cache entry: .* does not match its checksum; recomputing it"):
        again, info = _fit(labeled, tmp_path)
    assert not info.hit and first.path.read_bytes() == data  # rewritten whole
    obs, act = labeled.dataset.observations, labeled.dataset.actions
    np.testing.assert_array_equal(again.predict(obs, act), model.predict(obs, act))
    first.path.with_suffix(".json").unlink()  # a half-written entry: the model without its card
    assert not _fit(labeled, tmp_path)[1].hit


def test_half_written_augment_entry_is_recomputed(labeled, tmp_path):
    from sb3_pref.pipeline import augment_preferences

    score, _ = _fit(labeled, tmp_path)
    kw = {"dataset": labeled.dataset, "cache_root": tmp_path, "score_key": "k", "n_pairs": 30, "n_candidates": 60,
          "k_max": 4, "segment_length": SEG}  # fmt: skip
    _, pairs, _, _ = augment_preferences(labeled, "cuda", score, **kw)
    folder = next((tmp_path / "augment").iterdir())
    assert {p.name for p in folder.iterdir()} >= {"refined.csv", "diagnostics.json", "card.json"}
    (folder / "card.json").unlink()  # killed before the card: incomplete
    aug, again, _, _ = augment_preferences(labeled, "cuda", score, **kw)
    assert aug is not None  # recomputed, not read back
    np.testing.assert_array_equal(again.start_1, pairs.start_1)
    (folder / "refined.csv").write_text("garbage")
    with pytest.warns(UserWarning, match=r"refined.csv does not match its checksum"):
        assert augment_preferences(labeled, "cuda", score, **kw)[0] is not None


def test_stale_temp_files_are_removed(tmp_path):
    folder = tmp_path / "cache" / "score"
    folder.mkdir(parents=True)
    with atomic_path(folder / "keep.pt") as tmp:
        tmp.write_text("x")
        stale = folder / ("." + tmp.name.lstrip(".").replace("keep", "old", 1))
    stale.write_text("left by a killed run")
    young = folder / ".young.pt.abcd1234.tmp.pt"
    young.write_text("a live writer's")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    clean_cache(tmp_path / "cache")
    assert sorted(p.name for p in folder.iterdir()) == sorted(["keep.pt", young.name])
    assert remove_stale_temps(folder, older_than=-1) == [young]


def test_killed_run_is_marked_incomplete(tmp_path):
    run = tmp_path / "iql" / "point-reach_1"
    run.mkdir(parents=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run / RUNNING).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    assert run_state(run) == "incomplete"
    (run / RUNNING).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    assert run_state(run) == "running"
    (run / "summary.json").write_text("{}")
    assert run_state(run) == "finished"


def test_benchmark_sorts_runs_by_number_and_sees_killed_ones(tmp_path):
    from sb3_pref.zoo import benchmark as bench

    folder = tmp_path / "runs" / "point-reach" / "cuda" / "seed_0"
    for n in (2, 10):
        (folder / "iql" / f"point-reach_{n}").mkdir(parents=True)
        (folder / "iql" / f"point-reach_{n}" / "summary.json").write_text("{}")
    killed = folder / "iql" / "point-reach_11"
    killed.mkdir()
    job = bench.Job("point-reach", "cuda", 0, folder, ())
    assert job.finished_run().name == "point-reach_10"  # _10 after _2, as numbers
    assert job.incomplete_runs() == [killed]
