"""Preference Transformer: learns a tiny problem; causal, left-padded relabeling windows; persistence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_pref.data import OfflineDataset
from sb3_pref.reward import PTReward, relabel
from sb3_pref.utils import DataError

from conftest import linear_reward_dataset, return_prefs, without_dataset

SEG = 10
TINY = dict(n_layers=1, embed_dim=32, pref_attn_dim=16, dropout=0.0, learning_rate=1e-3, random_state=0)

pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def data(one_thread_module):
    ds = linear_reward_dataset()
    return ds, return_prefs(ds, 300, SEG), return_prefs(ds, 300, SEG, "val", seed=1)


@pytest.fixture(scope="module")
def fitted(data):
    _, train, val = data
    return PTReward(n_epochs=8, **TINY).fit(train, val)


def test_learns_a_tiny_problem(data, fitted):
    _, train, val = data
    untrained = PTReward(n_epochs=1, **dict(TINY, learning_rate=1e-12)).fit(train, val)
    assert fitted.val_accuracy_ > 0.75
    assert fitted.val_accuracy_ > untrained.val_accuracy_ + 0.2
    assert fitted.train_accuracy_ >= fitted.val_accuracy_
    loss = fitted.history_["train_loss"]
    assert loss.shape == (8,) and loss[-1] < 0.6 * loss[0]
    assert fitted.best_epoch_ == int(loss.argmin()) and fitted.best_loss_ == pytest.approx(loss.min())


def test_default_is_paper_faithful():
    model = PTReward()
    assert (model.n_layers, model.n_heads, model.embed_dim, model.dropout) == (3, 1, 256, 0.1)
    assert (model.learning_rate, model.weight_decay, model.context_length) == (1e-4, 0.01, 25)
    net = model._build(39, 4, 25)
    assert len(net.blocks) == 3 and net.embed_obs.out_features == 256 and net.pref.out_features == 2 * 256 + 1


def test_predict_dataset_shape_and_left_padded_windows(data, fitted):
    ds = data[0]
    w = fitted.context_length
    assert w == 25
    r = fitted.predict_dataset(ds)
    assert r.shape == (len(ds),) and r.dtype == np.float32 and np.all(np.isfinite(r))
    net = fitted.net_

    def window_reward(rows: np.ndarray) -> float:
        o = torch.as_tensor(ds.observations[rows])[None]
        a = torch.as_tensor(ds.actions[rows])[None]
        t = torch.arange(1, len(rows) + 1)[None]
        with torch.no_grad():
            return float(net(o, a, t, torch.ones_like(t, dtype=torch.bool))[1][0, -1])

    start = int(ds.episode_starts[3])
    # at an episode's first step the window holds only that step (the rest is padding, masked out)
    assert r[start] == pytest.approx(window_reward(np.array([start])), abs=1e-5)
    # 7 steps in: the 7 steps so far; 40 steps in: the 25 latest steps
    assert r[start + 6] == pytest.approx(window_reward(np.arange(start, start + 7)), abs=1e-5)
    assert r[start + 40] == pytest.approx(window_reward(np.arange(start + 40 - w + 1, start + 41)), abs=1e-5)


def test_windows_are_causal_and_stay_in_their_episode(data, fitted):
    ds = data[0]
    w = fitted.context_length
    base = fitted.predict_dataset(ds)
    start = int(ds.episode_starts[5])

    def changed_after(row: int) -> np.ndarray:
        fields = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes")
        pert = OfflineDataset(**{k: getattr(ds, k).copy() for k in fields}, episode_starts=ds.episode_starts)
        pert.observations[row] += 3.0
        return np.abs(fitted.predict_dataset(pert) - base) > 1e-6

    # the last step of episode 4 never reaches episode 5
    diff = changed_after(start - 1)
    assert not diff[start:].any() and diff[start - 1]
    # a step affects itself and the next w - 1 steps only
    t = start + 10
    diff = changed_after(t)
    assert not diff[:t].any() and diff[t : t + w].all() and not diff[t + w :].any()


def test_predict_matches_predict_dataset_and_relabel(data, fitted):
    ds = data[0]
    full = fitted.predict_dataset(ds)
    np.testing.assert_allclose(fitted.predict(ds.observations, ds.actions, ds.episode_starts[:-1]), full, atol=1e-6)
    np.testing.assert_allclose(relabel(ds, fitted), full)
    scaled = relabel(ds, fitted, normalize="minmax")
    assert scaled.min() == 0 and scaled.max() == pytest.approx(1)
    # without episode_starts the rows are one episode: windows then cross the first boundary
    one = fitted.predict(ds.observations[:60], ds.actions[:60])
    np.testing.assert_allclose(one[:50], full[:50], atol=1e-6)
    assert not np.allclose(one[50:], full[50:60])
    with pytest.raises(DataError, match="episode_starts"):
        fitted.predict(ds.observations[:60], ds.actions[:60], np.array([5, 20]))


def test_determinism_and_save_load(tmp_path, data, fitted):
    ds, train, _ = data
    sub = train.subset(np.arange(64))
    a = PTReward(n_epochs=2, **dict(TINY, dropout=0.1)).fit(sub)
    b = PTReward(n_epochs=2, **dict(TINY, dropout=0.1)).fit(sub)
    c = PTReward(n_epochs=2, **dict(TINY, dropout=0.1, random_state=1)).fit(sub)
    np.testing.assert_array_equal(a.predict_dataset(ds), b.predict_dataset(ds))
    assert not np.allclose(a.predict_dataset(ds), c.predict_dataset(ds))

    path = fitted.save(tmp_path / "pt.pt")
    loaded = PTReward.load(path)
    np.testing.assert_array_equal(loaded.predict_dataset(ds), fitted.predict_dataset(ds))
    assert loaded.get_params() == fitted.get_params()
    assert loaded.val_accuracy_ == fitted.val_accuracy_ and loaded.best_epoch_ == fitted.best_epoch_
    other = linear_reward_dataset(n_episodes=2)
    other.actions = np.zeros((len(other), 3), np.float32)
    msg = r"dataset has obs_dim=6, act_dim=3, but the model was fitted with obs_dim=6, act_dim=2"
    with pytest.raises(ValueError, match=msg):
        loaded.predict_dataset(other)
    with pytest.raises(DataError, match="not a PTReward file"):
        from sb3_pref.reward import RewardEnsemble

        RewardEnsemble(hidden_sizes=(4,), n_members=1, n_epochs=1).fit(sub).save(tmp_path / "ens.pt")
        PTReward.load(tmp_path / "ens.pt")


def test_unbound_preferences_fail_cleanly(data):
    train = data[1]
    unbound = without_dataset(train)
    with pytest.raises(DataError, match=r"PTReward.fit: preferences are not bound to an OfflineDataset"):
        PTReward(**TINY).fit(unbound)
