"""``sb3-pref augment`` and ``sb3-pref train`` share the stage cache: the score ensemble is trained once."""

import json
from pathlib import Path

import numpy as np
import pytest

from sb3_pref.commands import train as train_cmd
from sb3_pref.commands.main import main
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.reward.ensemble import RewardEnsemble

from conftest import mixed_quality_dataset as make_dataset
from test_augment import L


@pytest.fixture
def fits(tmp_path, monkeypatch, one_thread):
    """A fresh ``$SB3_PREF_DATA`` and a record of every ``RewardEnsemble.fit`` (its kind and data size)."""
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    calls = []
    original = RewardEnsemble.fit

    def counting_fit(self, preferences, *args, **kwargs):
        calls.append((self.kind, len(preferences)))
        return original(self, preferences, *args, **kwargs)

    monkeypatch.setattr(RewardEnsemble, "fit", counting_fit)
    yield calls


def score_fits(calls):
    return [c for c in calls if c[0] == "exp"]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return make_dataset(n_episodes=60, T=50).save(tmp_path_factory.mktemp("ds") / "ds.npz")


def augment_argv(dataset, out, method, *extra):
    return ["augment", "--env", "synthetic", "--method", method, "--dataset", str(dataset), "--out", str(out),
            "--n-feedback", "60", "--n-pairs", "400", "--n-candidates", "500", "--segment-length", str(L),
            "--n-members", "3", "--epochs", "3", "--k-max", "6", *extra]  # fmt: skip


def diagnostics(out):
    return json.loads((Path(out) / "diagnostics.json").read_text())


def test_second_method_reuses_the_score_ensemble(fits, synthetic, tmp_path):
    assert main(augment_argv(synthetic, tmp_path / "cuda", "cuda")) == 0
    assert main(augment_argv(synthetic, tmp_path / "conf", "confidence")) == 0
    assert len(score_fits(fits)) == 1  # trained once, for cuda
    first, second = diagnostics(tmp_path / "cuda"), diagnostics(tmp_path / "conf")
    assert first["score_cache_hit"] is False and second["score_cache_hit"] is True
    assert first["augment_cache_hit"] is False and second["augment_cache_hit"] is False
    # The fit's time is reported on the hit too: the fit that wrote the cache entry.
    assert first["score_fit_seconds"] > 0 and second["score_fit_seconds"] == pytest.approx(first["score_fit_seconds"])
    for stats in (first, second):
        for key in ("seconds", "score_seconds", "score_model_seconds", "augment_seconds", "total_seconds"):
            assert stats[key] >= 0, key
        assert stats["seconds_from_scratch"] == pytest.approx(stats["score_fit_seconds"] + stats["seconds"])
        assert stats["total_seconds"] >= stats["augment_seconds"]
    assert first["score_seconds"] >= first["score_fit_seconds"]
    assert (tmp_path / "cuda" / "score_model.pt").read_bytes() == (tmp_path / "conf" / "score_model.pt").read_bytes()
    assert (tmp_path / "conf" / "heatmap.png").read_bytes()[:4] == b"\x89PNG"
    # The same command again: both stages come from the cache, with the same pairs.
    before = (tmp_path / "cuda" / "pairs.csv").read_bytes()
    assert main([*augment_argv(synthetic, tmp_path / "cuda", "cuda"), "--force"]) == 0
    assert len(score_fits(fits)) == 1
    again = diagnostics(tmp_path / "cuda")
    assert again["score_cache_hit"] is True and again["augment_cache_hit"] is True
    assert again["n_pairs"] == first["n_pairs"] and again["k"] == first["k"]
    assert (tmp_path / "cuda" / "pairs.csv").read_bytes() == before


def test_no_cache_recomputes_and_writes_nothing(fits, synthetic, tmp_path):
    cache = tmp_path / "data" / "cache"
    assert main(augment_argv(synthetic, tmp_path / "a", "cuda")) == 0
    entries = sorted(p.relative_to(cache) for p in cache.rglob("*"))
    assert main(augment_argv(synthetic, tmp_path / "b", "cuda", "--no-cache")) == 0
    assert len(score_fits(fits)) == 2
    stats = diagnostics(tmp_path / "b")
    assert stats["score_cache_hit"] is False and stats["augment_cache_hit"] is False and stats["score_fit_seconds"] > 0
    assert sorted(p.relative_to(cache) for p in cache.rglob("*")) == entries
    assert (tmp_path / "b" / "heatmap.png").read_bytes()[:4] == b"\x89PNG"
    assert RewardEnsemble.load(tmp_path / "b" / "score_model.pt").n_members_ == 3
    for name in ("labeled.csv", "pairs.csv", "refined.csv"):  # same seed, same outputs, cached or not
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_score_model_file_still_skips_training(fits, synthetic, tmp_path):
    assert main(augment_argv(synthetic, tmp_path / "a", "cuda", "--no-cache")) == 0
    argv = augment_argv(synthetic, tmp_path / "b", "uncertainty", "--score-model", str(tmp_path / "a" / "score_model.pt"))
    assert main(argv) == 0
    assert len(score_fits(fits)) == 1
    stats = diagnostics(tmp_path / "b")
    assert stats["score_cache_hit"] is None and stats["score_fit_seconds"] is None
    assert stats["score_model_file"].endswith("score_model.pt") and stats["n_pairs"] > 0


def test_lire_then_cuda_on_top_reuses_the_ranking(fits, synthetic, tmp_path):
    argv = [*augment_argv(synthetic, tmp_path / "lire", "lire"), "--n-feedback", "40"]
    assert main(argv) == 0
    assert main([*argv, "--force"]) == 0  # the LiRE stage from the cache: the same pairs (source "lire")
    stats = diagnostics(tmp_path / "lire")
    assert stats["augment_cache_hit"] is True and stats["score_cache_hit"] is None and stats["n_pairs"] > 0
    pairs = PreferenceDataset.load(tmp_path / "lire" / "pairs.csv")
    assert len(pairs) == stats["n_pairs"] and set(pairs.source) == {"lire"}
    top = [*augment_argv(synthetic, tmp_path / "lc", "lire+cuda"), "--n-feedback", "40"]
    assert main(top) == 0
    assert main([*top, "--out", str(tmp_path / "lc2")]) == 0
    assert score_fits(fits) == [("exp", len(pairs))]  # the score ensemble on LiRE's pairs, trained once
    second = diagnostics(tmp_path / "lc2")
    assert second["ranking_cache_hit"] is True and second["score_cache_hit"] is True
    assert (tmp_path / "lc" / "pairs.csv").read_bytes() == (tmp_path / "lc2" / "pairs.csv").read_bytes()


def test_score_key_ignores_spelled_out_defaults(fits):
    from sb3_pref.pipeline.cache import fingerprint_dataset, fit_cached
    from sb3_pref.reward.ensemble import RewardEnsemble

    ds = make_dataset(n_episodes=40, T=40)
    labeled = ScriptedTeacher(segment_length=L).sample(ds, 30, L, seed=0)
    fp = fingerprint_dataset(ds)

    def fit(**kw):
        return fit_cached("score", RewardEnsemble, {"kind": "exp", "random_state": 0, **kw}, labeled, fp)[1]

    a = fit(n_members=2, n_epochs=1)
    b = fit(n_members=2, n_epochs=1, learning_rate=1e-3, batch_size=32, verbose=0)
    assert a.key == b.key and b.hit and len(score_fits(fits)) == 1
    c = fit(n_members=2, n_epochs=1, batch_size=16)
    assert c.key != a.key and not c.hit


# ---------------------------------------------------------------------------------------------- with sb3-pref train
TRAIN_PARAMS = [
    "feedback.segment_length:10", "score.n_epochs:1", "score.n_members:7", "reward.n_epochs:1", "augmentation.n_pairs:150",
    "augmentation.n_candidates:150", "augmentation.k_max:6", "log_interval:15", "final_eval_episodes:1",
]  # fmt: skip


def train_argv(dataset, logs, seed=0):
    return ["--env", "point-reach", "--dataset", str(dataset), "-n", "10", "--eval-freq", "-1", "--n-feedback", "30",
            "--seed", str(seed), "-f", str(logs), "--verbose", "0", "-params", *TRAIN_PARAMS]  # fmt: skip


def point_augment_argv(dataset, out, seed=0, *extra):
    # The same inputs as train_argv: the yml's 7 x MR-exp score ensemble (here 1 epoch), its z, the same labels.
    return ["augment", "--env", "point-reach", "--method", "cuda", "--dataset", str(dataset), "--out", str(out),
            "--n-feedback", "30", "--n-pairs", "150", "--n-candidates", "150", "--segment-length", "10",
            "--n-members", "7", "--epochs", "1", "--k-max", "6", "--seed", str(seed), *extra]  # fmt: skip


@pytest.fixture(scope="module")
def point(tmp_path_factory):
    return make_point_dataset(40, seed=0).save(tmp_path_factory.mktemp("point") / "point.npz")


def test_train_after_augment_reuses_the_score_model(fits, point, tmp_path):
    assert main(point_augment_argv(point, tmp_path / "aug")) == 0
    assert len(score_fits(fits)) == 1
    assert train_cmd.main(train_argv(point, tmp_path / "logs")) == 0
    assert len(score_fits(fits)) == 1  # train trained its reward model only
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    diag = json.loads((run / "diagnostics.json").read_text())
    assert diag["cache_hits"]["score"] is True and diag["cache_hits"]["augment"] is True
    assert diag["score_cache_hit"] is True and diag["augment_cache_hit"] is True
    assert diag["score_fit_seconds"] == pytest.approx(diagnostics(tmp_path / "aug")["score_fit_seconds"])
    augmented = PreferenceDataset.load(run / "augmented_preferences.csv")
    assert augmented.to_frame().equals(PreferenceDataset.load(tmp_path / "aug" / "pairs.csv").to_frame())


def test_augment_after_train_reuses_the_score_model(fits, point, tmp_path):
    # train --seed 1 uses the dataset and labels of seed 0 (data.seed, feedback.seed); augment --seed 1 would
    # label with seed 1, so --feedback-seed 0 gives it the same labels (and the same cache entry).
    assert train_cmd.main(train_argv(point, tmp_path / "logs", seed=1)) == 0
    diag = json.loads((tmp_path / "logs" / "iql" / "point-reach_1" / "diagnostics.json").read_text())
    assert diag["score_cache_hit"] is False and diag["score_fit_seconds"] > 0 and diag["augment_seconds"] >= 0
    assert diag["seconds_from_scratch"] == pytest.approx(diag["score_fit_seconds"] + diag["seconds"])
    assert len(score_fits(fits)) == 1
    assert main(point_augment_argv(point, tmp_path / "other", 1)) == 0  # labels of seed 1: a new entry
    assert len(score_fits(fits)) == 2
    assert main(point_augment_argv(point, tmp_path / "same", 1, "--feedback-seed", "0")) == 0
    assert len(score_fits(fits)) == 2
    stats = diagnostics(tmp_path / "same")
    assert stats["score_cache_hit"] is True and stats["augment_cache_hit"] is True and stats["feedback_seed"] == 0
    np.testing.assert_allclose(stats["score_fit_seconds"], diag["score_fit_seconds"])
