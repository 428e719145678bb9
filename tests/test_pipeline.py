"""make_pref_env and its stages on the tiny point env (real teacher, ensembles, augmenters, wrapper and IQL)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from sb3_pref import IQL, evaluate, make_pref_env
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.pipeline import PipelineResult, detect_feedback_format, load_feedback, run_pipeline
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import DataError

SEG = 10
# Tiny settings: 40 labeled pairs of 10 steps, 2 epochs, 200 augmented pairs.
TINY = dict(
    n_feedback=40,
    segment_length=SEG,
    score_kwargs=dict(n_epochs=2),
    reward_kwargs=dict(n_epochs=2),
    augment_kwargs=dict(n_pairs=200, n_candidates=200, k_max=6),
    verbose=0,
)


# Tiny models: one thread avoids oversubscription on a shared 2-core machine. Restored afterwards.
pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(autouse=True)
def _cache_dir(monkeypatch, tmp_path_factory):
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path_factory.getbasetemp() / "sb3_pref_data"))


@pytest.fixture(scope="module")
def ds():
    return make_point_dataset(40, seed=0)


@pytest.fixture(scope="module")
def cuda_env(ds, tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SB3_PREF_DATA", str(tmp_path_factory.getbasetemp() / "sb3_pref_data"))
        return make_pref_env("point-reach", dataset=ds, augment="cuda", seed=0, **TINY)


def test_cuda_pipeline_wrapper_carries_relabeled_dataset(cuda_env, ds):
    result = cuda_env.get_wrapper_attr("pipeline")
    assert isinstance(result, PipelineResult)
    data = cuda_env.get_wrapper_attr("get_dataset")()
    np.testing.assert_array_equal(data["observations"], ds.observations)
    # The carried rewards are the reward ensemble's mean (3 x MR-linear, in [0, 2]), not the ground truth.
    assert isinstance(result.reward_model, RewardEnsemble) and result.reward_model.kind == "linear"
    assert result.reward_model.n_members_ == 3
    np.testing.assert_allclose(data["rewards"], result.reward_model.predict(ds.observations, ds.actions), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(result.rewards, data["rewards"])
    assert data["rewards"].min() >= 0 and data["rewards"].max() <= 2
    assert not np.allclose(data["rewards"], ds.rewards)
    # Stage outputs: 7 x MR-exp score ensemble, F_aug from CUDA, F_refined = F_l + F_aug.
    assert result.score_model.kind == "exp" and result.score_model.n_members_ == 7
    assert len(result.preferences) == 40 and set(result.preferences.source) == {"teacher"}
    assert len(result.augmented) > 0 and set(result.augmented.source) == {"aug:cuda"}
    assert len(result.refined) == len(result.preferences) + len(result.augmented)
    # CUDA's pairs agree with the ground truth far above chance (0.5) on this easy task.
    assert result.diagnostics["agreement"] > 0.8
    assert result.diagnostics["kl"] >= 0
    assert {"labels", "score", "augment", "reward", "relabel"} <= set(result.timings)
    # Learned rewards rank segments like the ground truth (Spearman-free check: pairwise agreement on test pairs).
    test_pairs = ScriptedTeacher(segment_length=SEG).sample(ds, 200, SEG, seed=123, split="all")
    hard = test_pairs.mu != 0.5
    r1 = ds.segment_returns(test_pairs.episode_1, test_pairs.start_1, SEG, rewards=data["rewards"])
    r2 = ds.segment_returns(test_pairs.episode_2, test_pairs.start_2, SEG, rewards=data["rewards"])
    assert np.mean((r2 > r1)[hard] == (test_pairs.mu[hard] > 0.5)) > 0.75


def test_iql_learns_from_pref_env(cuda_env):
    """IQL trained on the pipeline's env (its dataset relabeled by the learned reward) beats the untrained policy on
    the task's ground-truth return, same 20 episodes (seeds 100-119).

    Measured over IQL seeds 0-7 at 300 steps: untrained -39 to -56, trained -23 to -28 (gain +14.6 to +32.9; seed 0,
    used here: -41.9 -> -27.3). Success (within 0.1 of the goal) is too noisy at this budget (0.0 to 0.3)."""
    model = IQL("MlpPolicy", cuda_env, n_steps=300, batch_size=64, seed=0, policy_kwargs={"net_arch": [32, 32]})
    before = evaluate(model, make_point_env(), n_episodes=20, seed=100)
    model.learn()
    after = evaluate(model, make_point_env(), n_episodes=20, seed=100)
    assert model.num_timesteps == 300
    # it trained on the learned rewards (the wrapper's get_dataset()), not on the ground truth
    learned = cuda_env.get_wrapper_attr("get_dataset")()["rewards"]
    np.testing.assert_array_equal(model._sampler.table[:, -2].numpy(), learned)
    assert after["mean_return"] > before["mean_return"] + 8.0, (before["mean_return"], after["mean_return"])
    action, _ = model.predict(cuda_env.observation_space.sample(), deterministic=True)
    assert action.shape == cuda_env.action_space.shape


def test_second_call_is_a_cache_hit_with_identical_rewards(cuda_env, ds):
    first = cuda_env.get_wrapper_attr("pipeline")
    assert first.cache_hits == {"score": False, "augment": False, "reward": False}
    again = run_pipeline("point-reach", ds, augment="cuda", seed=0, **TINY).cache_hits
    assert again == {"score": True, "augment": True, "reward": True}
    second = make_pref_env("point-reach", dataset=ds, augment="cuda", seed=0, **TINY).get_wrapper_attr("pipeline")
    np.testing.assert_array_equal(first.rewards, second.rewards)
    assert first.refined.to_frame().equals(second.refined.to_frame())
    # Recomputed from scratch (no cache): the same seed gives the same rewards.
    fresh = run_pipeline("point-reach", ds, augment="cuda", seed=0, cache=False, **TINY)
    assert fresh.cache_hits == {"score": False, "augment": False, "reward": False}
    np.testing.assert_array_equal(fresh.rewards, first.rewards)
    # Another seed is another score ensemble, augmentation and reward model.
    other = run_pipeline("point-reach", ds, augment="cuda", seed=1, relabel_rewards=False, **TINY).cache_hits
    assert other == {"score": False, "augment": False, "reward": False}


def test_gt_reward_is_the_ground_truth(ds):
    env = make_pref_env("point-reach", dataset=ds, reward="gt", seed=0, **TINY)
    result = env.get_wrapper_attr("pipeline")
    np.testing.assert_array_equal(env.get_wrapper_attr("get_dataset")()["rewards"], ds.rewards)
    assert result.reward_model is None and result.score_model is None


def test_augment_none_is_the_mr_linear_baseline(ds):
    result = make_pref_env("point-reach", dataset=ds, augment="none", seed=0, **TINY).get_wrapper_attr("pipeline")
    assert result.score_model is None and result.augmenter is None
    assert len(result.augmented) == 0 and result.refined is result.preferences
    assert "score" not in result.timings and result.reward_model.kind == "linear"


def test_mr_exp_and_pt_reward_models(ds):
    from sb3_pref.reward.pt import PTReward

    kw = {**TINY, "reward_kwargs": dict(n_epochs=1)}
    exp = make_pref_env("point-reach", dataset=ds, augment="none", reward="mr-exp", seed=0, **kw).get_wrapper_attr("pipeline")
    assert exp.reward_model.kind == "exp" and exp.reward_model.n_members_ == 3
    assert exp.rewards.min() >= -1 and exp.rewards.max() <= 1
    kw["reward_kwargs"] = dict(n_epochs=1, n_layers=1, embed_dim=16, pref_attn_dim=16, context_length=SEG)
    env = make_pref_env("point-reach", dataset=ds, augment="none", reward="pt", seed=0, **kw)
    pt = env.get_wrapper_attr("pipeline")
    assert isinstance(pt.reward_model, PTReward)
    np.testing.assert_allclose(pt.rewards, pt.reward_model.predict_dataset(ds), rtol=1e-5, atol=1e-6)
    again = run_pipeline("point-reach", ds, augment="none", reward="pt", seed=0, relabel_rewards=False, **kw)
    assert again.cache_hits["reward"] and isinstance(again.reward_model, PTReward)


def test_given_preferences_are_used_as_labels(ds):
    prefs = ScriptedTeacher(segment_length=SEG).sample(ds, 30, SEG, seed=5)
    result = run_pipeline("point-reach", ds, prefs, augment="none", seed=0, relabel_rewards=False, **TINY)
    assert result.preferences.to_frame().equals(prefs.to_frame())


def test_bad_choices_fail_cleanly(ds):
    with pytest.raises(ValueError, match=r"unknown augmentation.method 'cdua' \(did you mean 'cuda'\?\)"):
        run_pipeline("point-reach", ds, augment="cdua")
    with pytest.raises(ValueError, match=r"unknown reward.model 'mr-lin' \(did you mean 'mr-linear'\?\)"):
        run_pipeline("point-reach", ds, reward="mr-lin")


def test_feedback_formats_are_detected_and_checked(ds, tmp_path):
    prefs = ScriptedTeacher(segment_length=SEG).sample(ds, 5, SEG, seed=1)
    prefs.save(tmp_path / "labels.csv")
    prefs.save(tmp_path / "labels.parquet")
    g1 = ds.episode_starts[prefs.episode_1] + prefs.start_1
    g2 = ds.episode_starts[prefs.episode_2] + prefs.start_2
    (tmp_path / "human.txt").write_text("".join(f"{a} {b} 1\n" for a, b in zip(g1, g2, strict=True)))
    (tmp_path / "ranks.txt").write_text(f"0 [{g1[0]}]\n1 [{g1[1]}, {g2[1]}]\n")
    with open(tmp_path / "uni.pkl", "wb") as fh:
        pickle.dump({"indices_1": g1, "indices_2": g2, "human_label": np.zeros(5, dtype=int)}, fh)
    with open(tmp_path / "pt.pkl", "wb") as fh:
        pickle.dump({"indices": g1, "indices_2": g2, "label_human": np.ones(5)}, fh)
    expected = {"labels.csv": "native", "labels.parquet": "native", "human.txt": "lire_txt", "ranks.txt": "lire_rlt",
                "uni.pkl": "uni_rlhf", "pt.pkl": "pt"}  # fmt: skip
    for name, fmt in expected.items():
        assert detect_feedback_format(tmp_path / name) == fmt, name
        loaded = load_feedback(tmp_path / name, ds, SEG)
        assert loaded.dataset is ds and len(loaded) > 0
    native = load_feedback(tmp_path / "labels.csv", ds, SEG)
    np.testing.assert_array_equal(native.mu, prefs.mu)
    # Labels that point outside the dataset stop with the file and field named.
    frame = prefs.to_frame()
    frame.loc[2, "episode_1"] = 999
    PreferenceDataset.from_frame(frame).save(tmp_path / "bad.csv")
    with pytest.raises(DataError, match=r"bad\.csv: field 'episode_1': pair 2: episode 999 is out of range \[0, 40\)"):
        load_feedback(tmp_path / "bad.csv", ds, SEG)
    with pytest.raises(
        DataError, match=r"labels\.csv: field 'length_1': labels hold 10-step segments but the segment length is 25"
    ):
        load_feedback(tmp_path / "labels.csv", ds, 25)
    (tmp_path / "odd.txt").write_text("hello world\n")
    with pytest.raises(DataError, match=r"odd\.txt: cannot tell the label format from the first line 'hello world'"):
        detect_feedback_format(tmp_path / "odd.txt")


def test_oprl_query_replaces_the_random_labels_and_is_cached(ds):
    kw = {**TINY, "oprl_kwargs": dict(n_rounds=2, pool_size=100)}
    result = run_pipeline("point-reach", ds, augment="none", seed=0, relabel_rewards=False, query="oprl", **kw)
    prefs = result.preferences
    # Same budget as the random labels, chosen by OPRL and labeled by the scripted teacher.
    assert len(prefs) == 40 and set(prefs.source) == {"oprl"} and prefs.dataset is ds
    np.testing.assert_array_equal(prefs.mu, ScriptedTeacher(segment_length=SEG).label(ds, prefs).mu)
    random_labels = run_pipeline("point-reach", ds, augment="none", seed=0, relabel_rewards=False, **TINY).preferences
    assert not np.array_equal(prefs.start_1, random_labels.start_1)
    assert result.refined is prefs  # the later stages take them unchanged
    assert result.diagnostics["oprl"]["pairs_per_round"] == [20, 20] and result.diagnostics["oprl"]["pool_sizes"] == [20, 100]
    # The disagreement ensemble takes the score ensemble's settings: 7 members, score_kwargs' 2 epochs.
    assert result.config.oprl_kwargs()["ensemble_kwargs"] == {"kind": "exp", "n_members": 7, "n_epochs": 2}
    assert result.cache_hits == {"labels": False, "augment": False, "reward": False}
    again = run_pipeline("point-reach", ds, augment="none", seed=0, relabel_rewards=False, query="oprl", **kw)
    assert again.cache_hits == {"labels": True, "augment": False, "reward": True}  # augment none: nothing cached
    assert again.preferences.to_frame().equals(prefs.to_frame())
    # Recomputed without the cache, the same seed selects the same pairs.
    fresh = run_pipeline("point-reach", ds, augment="none", seed=0, relabel_rewards=False, query="oprl", cache=False, **kw)
    assert fresh.preferences.to_frame().equals(prefs.to_frame())


def test_oprl_query_bad_combinations_fail_cleanly(ds):
    prefs = ScriptedTeacher(segment_length=SEG).sample(ds, 10, SEG, seed=5)
    with pytest.raises(ValueError, match=r"query='oprl' selects and labels its own pairs; it cannot use given preferences"):
        run_pipeline("point-reach", ds, prefs, augment="none", query="oprl", **TINY)
    with pytest.raises(ValueError, match=r"feedback.query oprl cannot be combined with augmentation.method lire"):
        run_pipeline("point-reach", ds, augment="lire", query="oprl", **TINY)
    with pytest.raises(ValueError, match=r"n_rounds \(50\) cannot exceed n_feedback \(40\)"):
        run_pipeline("point-reach", ds, augment="none", query="oprl", oprl_kwargs=dict(n_rounds=50), **TINY)
    with pytest.raises(ValueError, match=r"unknown hyperparameter feedback\.oprl\.n_round; did you mean 'n_rounds'\?"):
        run_pipeline("point-reach", ds, augment="none", query="oprl", oprl_kwargs=dict(n_round=2), **TINY)
    with pytest.raises(ValueError, match=r"oprl_kwargs apply only with query='oprl'"):
        run_pipeline("point-reach", ds, augment="none", oprl_kwargs=dict(n_rounds=2), **TINY)
    with pytest.raises(ValueError, match=r"unknown feedback.query 'opr' \(did you mean 'oprl'\?\)"):
        run_pipeline("point-reach", ds, augment="none", query="opr", **TINY)
