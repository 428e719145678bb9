"""Preference Transformer: learns a tiny problem; the PT code's ReLU MLP, warm-up + cosine schedule, weight decay and
best-evaluation-loss checkpoint; causal, left-padded relabeling windows; persistence."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sb3_pref.data import OfflineDataset
from sb3_pref.reward import PTReward, relabel
from sb3_pref.reward.pt import _pair_loss, learning_rate_at
from sb3_pref.utils import DataError

from conftest import linear_reward_dataset, return_prefs, reversed_labels, without_dataset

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
    # with val_preferences, the epoch kept is the one with the lowest loss on them
    val_loss = fitted.history_["val_loss"]
    assert fitted.selection_ == "val_preferences" and fitted.val_indices_ is None
    assert val_loss is fitted.val_loss_ and val_loss.shape == (8,) and np.all(np.isfinite(val_loss))
    assert fitted.best_epoch_ == int(val_loss.argmin()) and fitted.best_loss_ == pytest.approx(val_loss.min())


def test_default_is_paper_faithful():
    model = PTReward()
    assert (model.n_layers, model.n_heads, model.embed_dim, model.dropout) == (3, 1, 256, 0.1)
    assert (model.learning_rate, model.weight_decay, model.context_length) == (1e-4, 1e-4, 25)
    assert (model.lr_schedule, model.warmup_fraction, model.val_fraction, model.val_holdout) == ("cosine", 0.1, 0.1, False)
    assert (model.batch_size, model.n_epochs) == (32, 200)
    net = model._build(39, 4, 25)
    assert len(net.blocks) == 3 and net.embed_obs.out_features == 256 and net.pref.out_features == 2 * 256 + 1
    # 500 pairs in batches of 32: 200 epochs of 16 updates, 3,200 in all, 320 of warm-up
    assert model._schedule_steps(500) == (200, 3200, 320)


def test_gpt_mlp_is_relu():
    """The PT code's GPT MLP applies ``activations='relu'``, not GPT-2's GELU."""
    block = PTReward()._build(6, 2, 10).blocks[0]
    assert isinstance(block.mlp[1], torch.nn.ReLU)
    x = torch.linspace(-3, 3, 7)
    assert torch.equal(block.mlp[1](x), torch.clamp(x, min=0))


def _closed_form(step: int, lr: float, total: int, warmup: int) -> float:
    """Warm-up from lr to 10 lr over ``warmup`` updates, then a half cosine back to lr at ``total``."""
    if step < warmup:
        return lr + 9 * lr * step / warmup
    return lr + 9 * lr * (1 + math.cos(math.pi * (step - warmup) / (total - warmup))) / 2


def test_learning_rate_schedule_is_warmup_then_cosine():
    lr, total, warmup = 1e-4, 3200, 320
    for step in (0, 1, 100, 319, 320, 321, 1000, 1760, 3000, 3199):
        assert learning_rate_at(step, lr, total, warmup) == pytest.approx(_closed_form(step, lr, total, warmup), rel=1e-12)
    assert learning_rate_at(0, lr, total, warmup) == pytest.approx(lr)  # starts at lr (optax init_value)
    assert learning_rate_at(warmup, lr, total, warmup) == pytest.approx(10 * lr)  # peak at the end of warm-up
    assert learning_rate_at(warmup + (total - warmup) // 2, lr, total, warmup) == pytest.approx(5.5 * lr)
    assert learning_rate_at(total, lr, total, warmup) == pytest.approx(lr)  # held at lr past the end
    assert learning_rate_at(5000, lr, total, warmup) == pytest.approx(lr)
    # no warm-up: the cosine starts at the peak; 'warmup' ('OnlyWarmup'): 0 -> lr, then lr; 'constant': lr
    assert learning_rate_at(0, lr, total, 0) == pytest.approx(10 * lr)
    assert [learning_rate_at(s, lr, 100, 4, "warmup") for s in (0, 2, 4, 50)] == pytest.approx([0, lr / 2, lr, lr])
    assert learning_rate_at(7, lr, 100, 4, "constant") == lr
    with pytest.raises(ValueError, match="lr_schedule must be one of cosine, warmup, constant, got 'step'"):
        PTReward(lr_schedule="step", **TINY).fit(return_prefs(linear_reward_dataset(n_episodes=2), 4, SEG))


def test_fit_follows_the_schedule(data):
    train = data[1].subset(np.arange(64))
    model = PTReward(n_epochs=10, batch_size=16, **dict(TINY, learning_rate=2e-4)).fit(train)
    lrs = model.history_["lr"]
    total, warmup = 10 * 4, int(10 * 0.1 * 4)
    assert (total, warmup) == (40, 4) and lrs.shape == (40,)
    np.testing.assert_allclose(lrs, [_closed_form(s, 2e-4, total, warmup) for s in range(total)], rtol=1e-12)
    assert lrs[0] == pytest.approx(2e-4) and lrs[4] == pytest.approx(2e-3) and lrs.argmax() == 4
    flat = PTReward(n_epochs=2, batch_size=16, lr_schedule="constant", **TINY).fit(train)
    assert np.all(flat.history_["lr"] == 1e-3)


def test_max_steps_caps_the_updates_in_whole_epochs_and_the_schedule_follows(data, tmp_path):
    """As RewardEnsemble's max_steps: the same update budget for PT on 500 pairs and on CUDA's ~10k."""
    train = data[1].subset(np.arange(64))  # 4 updates per epoch at batch 16
    capped = PTReward(n_epochs=15, max_steps=10, batch_size=16, **TINY).fit(train)
    plain = PTReward(n_epochs=3, batch_size=16, **TINY).fit(train)  # ceil(10 / 4) = 3 whole epochs
    assert capped.n_epochs_ == plain.n_epochs_ == 3 and capped.history_["lr"].shape == (12,)
    np.testing.assert_array_equal(capped.history_["lr"], plain.history_["lr"])  # warm-up and cosine over 12 updates
    a, b = capped.net_.state_dict(), plain.net_.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert PTReward(n_epochs=2, max_steps=1000, batch_size=16, **TINY).fit(train).n_epochs_ == 2
    capped.save(tmp_path / "pt.pt")
    loaded = PTReward.load(tmp_path / "pt.pt")
    assert loaded.max_steps == 10 and loaded.n_epochs_ == 3
    with pytest.raises(ValueError, match="max_steps must be a positive integer or None, got 0"):
        PTReward(max_steps=0, **TINY).fit(train)


def test_weight_decay_applies_to_every_parameter():
    """optax.adamw with no mask decays all parameters (kernels, biases, LayerNorm, embeddings): p -= lr * wd * p."""
    assert PTReward()._optimizer(torch.nn.Linear(2, 2)).param_groups[0]["weight_decay"] == 1e-4  # optax's default
    # a large lr * wd (1e-3) so that the decay shows in float32
    model = PTReward(n_layers=1, embed_dim=32, pref_attn_dim=16, learning_rate=0.1, weight_decay=0.01, random_state=0)
    net = model._build(6, 2, 10)
    with torch.no_grad():
        for p in net.parameters():
            p.uniform_(0.5, 1.5)  # LayerNorm biases start at 0: make every entry non-zero
    optimizer = model._optimizer(net)
    params = dict(net.named_parameters())
    grouped = [p for g in optimizer.param_groups for p in g["params"]]
    assert len(optimizer.param_groups) == 1 and optimizer.param_groups[0]["weight_decay"] == 0.01
    assert len(grouped) == len(params) and {id(p) for p in grouped} == {id(p) for p in params.values()}
    assert {"ln_in.weight", "ln_in.bias", "embed_time.weight", "blocks.0.qkv.bias", "blocks.0.ln_1.bias"} <= set(params)
    before = {k: v.detach().clone() for k, v in params.items()}
    for p in net.parameters():
        p.grad = torch.zeros_like(p)  # no gradient: the Adam step is 0, only the decoupled decay moves a weight
    optimizer.step()
    for name, p in params.items():
        torch.testing.assert_close(p.detach(), before[name] * (1 - 0.1 * 0.01), rtol=1e-6, atol=0, msg=name)
        assert torch.all(p.detach() < before[name]), name


def test_keeps_the_epoch_with_the_best_validation_loss(data, monkeypatch):
    _, train, val = data
    train, val = train.subset(np.arange(96)), val.subset(np.arange(60))
    snapshots = {}

    def snapshot(self, epoch, net):
        snapshots[epoch] = {k: v.detach().clone() for k, v in net.state_dict().items()}

    monkeypatch.setattr(PTReward, "_epoch_end", snapshot)
    # validation labels that contradict the training ones: the validation loss rises as PT learns
    flipped = reversed_labels(val)
    model = PTReward(n_epochs=5, **TINY).fit(train, flipped)
    val_loss, train_loss = model.history_["val_loss"], model.history_["train_loss"]
    assert sorted(snapshots) == list(range(5))
    assert model.best_epoch_ == int(val_loss.argmin()) and model.best_epoch_ < 4 and train_loss[-1] < train_loss[0]
    # the kept weights are that epoch's, bit for bit, and restoring them gives the same predictions
    best = snapshots[model.best_epoch_]
    assert all(torch.equal(v, best[k]) for k, v in model.net_.state_dict().items())
    assert not all(torch.equal(v, snapshots[4][k]) for k, v in model.net_.state_dict().items())
    restored = PTReward(n_epochs=5, **TINY)._build(6, 2, model.max_positions_)
    restored.load_state_dict(best)
    restored.eval()
    ds = data[0]
    with torch.no_grad():
        o, a = torch.as_tensor(ds.observations[:25])[None], torch.as_tensor(ds.actions[:25])[None]
        steps, valid = torch.arange(1, 26)[None], torch.ones(1, 25, dtype=torch.bool)
        np.testing.assert_array_equal(restored(o, a, steps, valid)[0].numpy(), model.net_(o, a, steps, valid)[0].numpy())
    # each epoch's recorded validation loss is that epoch's weights' loss on the validation pairs
    from sb3_pref.reward.pt import _segment_table

    v_obs, v_act, v_rows = _segment_table(flipped, torch.device("cpu"))
    for epoch, state in snapshots.items():
        restored.load_state_dict(state)
        loss = _pair_loss(restored, v_obs, v_act, v_rows, torch.as_tensor(flipped.mu), 1024)
        assert loss == pytest.approx(val_loss[epoch], rel=1e-5)
    assert model.val_accuracy_ == pytest.approx(1 - model.score(val), abs=1e-9)


def test_selection_split_of_the_training_pairs(data):
    _, train, _ = data
    train = train.subset(np.arange(120))
    kw = dict(TINY, n_epochs=3, batch_size=12)
    a, b = PTReward(**kw).fit(train), PTReward(**kw).fit(train)
    c = PTReward(**dict(kw, random_state=1)).fit(train)
    # int(0.1 * 120) = 12 pairs, drawn from random_state; they stay in training, as in the PT code
    assert a.selection_ == "train_subset" and a.val_indices_.shape == (12,) and len(set(a.val_indices_)) == 12
    np.testing.assert_array_equal(a.val_indices_, b.val_indices_)
    assert not np.array_equal(a.val_indices_, c.val_indices_)
    assert a.best_epoch_ == int(a.val_loss_.argmin()) and a.best_loss_ == pytest.approx(a.val_loss_.min())
    assert a.val_accuracy_ is None
    # held out: the 12 pairs leave the training set (108 pairs: 9 updates per epoch instead of 10)
    h = PTReward(val_holdout=True, **kw).fit(train)
    assert h.selection_ == "holdout" and h.history_["lr"].shape == (3 * 9,) and a.history_["lr"].shape == (3 * 10,)
    np.testing.assert_array_equal(h.val_indices_, a.val_indices_)
    # val_fraction=0: the lowest training loss picks the epoch
    t = PTReward(val_fraction=0.0, **kw).fit(train)
    assert t.selection_ == "train_loss" and t.val_loss_ is None and t.val_indices_ is None and "val_loss" not in t.history_
    assert t.best_epoch_ == int(t.history_["train_loss"].argmin())
    with pytest.raises(ValueError, match="leaves no pair to train on"):
        PTReward(val_holdout=True, val_fraction=0.5, **kw).fit(train.subset(np.arange(1)))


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
    assert loaded.selection_ == fitted.selection_ and loaded.val_indices_ is None
    for key in ("train_loss", "val_loss", "lr"):
        np.testing.assert_array_equal(loaded.history_[key], fitted.history_[key])
    split = PTReward(**dict(TINY, n_epochs=1)).fit(sub)
    again = PTReward.load(split.save(tmp_path / "split.pt"))
    np.testing.assert_array_equal(again.val_indices_, split.val_indices_)
    assert again.selection_ == "train_subset" and again.history_["val_loss"].shape == (1,)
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
