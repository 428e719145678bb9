"""OPRL's active query selection: spends the budget on disputed pairs, deterministic, and IQL on its relabeled
data beats an untrained policy."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_pref.algos.iql import IQL
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.envs.wrappers import LearnedRewardWrapper
from sb3_pref.evaluation import evaluate
from sb3_pref.reward.active import OPRLQuerySelector, select_queries_oprl
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.reward.relabel import pearson

TINY_ENSEMBLE = {"n_members": 3, "n_epochs": 15, "hidden_sizes": (64, 64)}

pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def ds():
    return make_point_dataset(200, seed=0)


def teacher() -> ScriptedTeacher:
    return ScriptedTeacher(segment_length=10, tie_ratio=0.05)


@pytest.fixture(scope="module")
def selector(ds) -> OPRLQuerySelector:
    return OPRLQuerySelector(
        n_feedback=90, n_rounds=3, pool_size=300, segment_length=10, ensemble_kwargs=TINY_ENSEMBLE, random_state=0
    ).fit(ds, teacher())


def test_oprl_spends_budget_on_disagreement(ds, selector):
    prefs = selector.preferences_
    assert len(prefs) == 90 and prefs.dataset is ds and set(prefs.source) == {"oprl"}
    assert np.bincount(selector.round_).tolist() == [30, 30, 30]
    assert selector.pool_sizes_.tolist() == [30, 300, 300]
    assert np.isnan(selector.disagreement_[:30]).all()  # round 0: random pairs, nothing to disagree on yet
    # labels are the teacher's on exactly these pairs
    np.testing.assert_array_equal(prefs.mu, teacher().label(ds, prefs).mu)
    # the last round's picks are the most disputed of a fresh pool under that round's ensemble: compare with
    # the disagreement of random pairs under the final ensemble
    pool = OPRLQuerySelector(segment_length=10)._candidates(ds, 300, np.random.default_rng(123))
    random_std = selector.ensemble_.prob_second(pool).std(axis=0)
    picked_std = selector.disagreement_[selector.round_ == 2]
    print(f"\nOPRL last-round disagreement: picked mean {picked_std.mean():.4f}, random pairs mean {random_std.mean():.4f}")
    assert picked_std.min() >= np.quantile(random_std, 0.5)
    assert picked_std.mean() > 2 * random_std.mean()


def test_oprl_is_deterministic(ds, selector):
    again = select_queries_oprl(
        ds, teacher(), n_feedback=90, n_rounds=3, pool_size=300, segment_length=10, ensemble_kwargs=TINY_ENSEMBLE, seed=0
    )
    for col in ("episode_1", "start_1", "episode_2", "start_2", "mu"):
        np.testing.assert_array_equal(getattr(again, col), getattr(selector.preferences_, col))


def test_oprl_then_iql_learns(ds, selector):
    # the exp (score-function) form: on this task's negative rewards the linear form's P = R2 / (R1 + R2)
    # fits poorly (Pearson 0.2-0.6 with the GT reward against 0.85-0.89 for exp, measured on 3 seeds)
    reward = RewardEnsemble(kind="exp", n_members=2, n_epochs=50, hidden_sizes=(64, 64), random_state=0)
    reward.fit(selector.preferences_)
    corr = pearson(ds, reward)
    assert corr > 0.7
    env = LearnedRewardWrapper(make_point_env(), reward, dataset=ds)
    model = IQL("MlpPolicy", env, seed=0, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    before = evaluate(model, make_point_env(), 30, seed=1)
    model.learn(1500)
    after = evaluate(model, make_point_env(), 30, seed=1)
    print(
        f"\nOPRL + exp reward (Pearson {corr:.3f}) + IQL, success / return: "
        f"untrained {before['success_rate']:.2f} / {before['mean_return']:.1f}, "
        f"trained {after['success_rate']:.2f} / {after['mean_return']:.1f}"
    )
    assert after["success_rate"] >= before["success_rate"] + 0.25, (before["success_rate"], after["success_rate"])
    assert after["mean_return"] > before["mean_return"] + 10.0, (before["mean_return"], after["mean_return"])


def test_oprl_bad_input(ds):
    with pytest.raises(ValueError, match=r"n_rounds \(6\) cannot exceed n_feedback \(5\)"):
        select_queries_oprl(ds, teacher(), n_feedback=5, n_rounds=6)
    with pytest.raises(ValueError, match="n_feedback must be a positive integer, got 0"):
        select_queries_oprl(ds, teacher(), n_feedback=0)
    with pytest.raises(ValueError, match="ensemble_kwargs must not set random_state"):
        select_queries_oprl(ds, teacher(), ensemble_kwargs={"random_state": 1})
    with pytest.raises(TypeError, match="teacher must have a label"):
        select_queries_oprl(ds, object(), n_feedback=10, n_rounds=1)
    with pytest.raises(ValueError, match="no episode in split 'train' is at least 60 steps long"):
        select_queries_oprl(ds, teacher(), n_feedback=10, n_rounds=1, segment_length=60)
