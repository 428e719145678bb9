"""MR reward ensembles, relabeling and diagnostics on a tiny dataset whose reward is a linear function of obs."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from sb3_pref.reward import RewardEnsemble, pearson, relabel
from sb3_pref.reward.networks import EnsembleMLP, output_activation, preference_loss, preference_prob
from sb3_pref.utils import DataError

from conftest import linear_reward_dataset, return_prefs, without_dataset

OBS_DIM, ACT_DIM, SEG = 6, 2, 10
SMALL = dict(hidden_sizes=(32, 32), n_members=3, random_state=0)

# tiny networks: a second OpenMP thread only adds contention on the shared 2-core machines
pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def data(one_thread_module):
    ds = linear_reward_dataset(obs_dim=OBS_DIM, act_dim=ACT_DIM)
    return ds, return_prefs(ds, 300, SEG), return_prefs(ds, 300, SEG, "val", seed=1)


@pytest.fixture(scope="module")
def fitted(data):
    _, train, val = data
    return {kind: RewardEnsemble(kind=kind, n_epochs=15, **SMALL).fit(train, val) for kind in ("exp", "linear")}


# ---------------------------------------------------------------- learning
# held-out accuracy and Pearson floors: the linear (reward) form separates high and low rewards sharply and
# tracks a linear ground truth less closely than the exp (score) form
@pytest.mark.parametrize(("kind", "min_acc", "min_r"), [("exp", 0.85, 0.8), ("linear", 0.72, 0.5)])
def test_learns_above_chance_and_untrained(data, fitted, kind, min_acc, min_r):
    ds, train, val = data
    model = fitted[kind]
    untrained = RewardEnsemble(kind=kind, n_epochs=1, learning_rate=1e-12, **SMALL).fit(train)
    assert model.score(val) > min_acc
    assert model.score(val) > untrained.score(val) + 0.15
    assert np.all(model.val_accuracy_ > min_acc - 0.05)
    assert model.val_accuracy_mean_ == pytest.approx(model.val_accuracy_.mean())
    assert pearson(ds, model) > min_r
    assert pearson(ds, model) > abs(pearson(ds, untrained)) + 0.3
    # the history records a falling training loss, one row per epoch and one column per member
    assert model.history_["train_loss"].shape == (15, 3)
    assert np.all(model.history_["train_loss"][-1] < model.history_["train_loss"][0])
    assert model.history_["val_loss"].shape == (15, 3)


def test_output_ranges(data, fitted):
    ds = data[0]
    r_exp = fitted["exp"].predict_members(ds.observations, ds.actions)
    r_lin = fitted["linear"].predict_members(ds.observations, ds.actions)
    assert r_exp.shape == r_lin.shape == (3, len(ds)) and r_exp.dtype == np.float32
    assert r_exp.min() >= -1 and r_exp.max() <= 1 and r_exp.min() < 0 < r_exp.max()
    assert r_lin.min() >= 0 and r_lin.max() <= 2 and r_lin.min() < 1 < r_lin.max()
    np.testing.assert_allclose(fitted["exp"].predict(ds.observations, ds.actions), r_exp.mean(0), rtol=1e-6)


def test_n_members_default_by_kind(data):
    train = data[1].subset(np.arange(20))
    exp = RewardEnsemble(kind="exp", hidden_sizes=(8,), n_epochs=1, random_state=0).fit(train)
    lin = RewardEnsemble(kind="linear", hidden_sizes=(8,), n_epochs=1, random_state=0).fit(train)
    assert exp.n_members is None and exp.n_members_ == 7 and lin.n_members_ == 3
    assert exp.predict_members(train.dataset.observations[:5], train.dataset.actions[:5]).shape == (7, 5)
    assert exp.n_features_in_ == OBS_DIM + ACT_DIM
    auto = RewardEnsemble(hidden_sizes=(8,), n_members=2, n_epochs=1, device="auto", random_state=0).fit(train)
    assert auto.device_ == torch.device("cuda" if torch.cuda.is_available() else "cpu")


def test_default_architecture_is_the_papers():
    net = RewardEnsemble()._build(43, None)
    assert [tuple(layer.weight.shape) for layer in net.layers] == [(7, 43, 256), (7, 256, 256), (7, 256, 1)]


# ---------------------------------------------------------------- ties
def test_ties_are_trained_and_excluded_from_accuracy(data):
    ds = data[0]
    prefs = return_prefs(ds, 200, SEG, tie=3.0)
    ties = prefs.mu == 0.5
    assert 10 < ties.sum() < 150
    model = RewardEnsemble(n_epochs=5, **SMALL).fit(prefs)
    p = model.prob_second(prefs)
    want = np.where(prefs.mu[~ties] > 0.5, p[:, ~ties] > 0.5, p[:, ~ties] < 0.5).mean(1)
    np.testing.assert_allclose(model.train_accuracy_, want)


def test_all_ties_warn_and_learn_equal_returns(data):
    ds = data[0]
    prefs = return_prefs(ds, 100, SEG)
    prefs.mu[:] = 0.5
    with pytest.warns(UserWarning, match=r"all 100 preference labels are ties \(mu = 0.5\)"):
        model = RewardEnsemble(n_epochs=10, **SMALL).fit(prefs)
    with pytest.warns(UserWarning, match="are ties"):
        start = RewardEnsemble(n_epochs=1, learning_rate=1e-12, **SMALL).fit(prefs)
    assert np.all(np.isnan(model.train_accuracy_)) and np.isnan(model.score(prefs))
    # ties pull the two returns together: P(2 > 1) moves towards 0.5
    assert np.abs(model.prob_second(prefs) - 0.5).mean() < 0.5 * np.abs(start.prob_second(prefs) - 0.5).mean()


# ---------------------------------------------------------------- checkpoint and determinism
def test_best_training_loss_checkpoint_is_kept(data):
    train = data[1]
    params = dict(SMALL, learning_rate=0.1, n_epochs=8)  # a large step makes the loss jump around
    model = RewardEnsemble(**params).fit(train)
    loss = model.history_["train_loss"]
    np.testing.assert_array_equal(model.best_epoch_, loss.argmin(0))
    np.testing.assert_allclose(model.best_loss_, loss.min(0), rtol=1e-6)
    assert np.any(model.best_epoch_ < params["n_epochs"] - 1), "the test needs a member whose best epoch is not the last"
    # member i's kept weights are those at the end of epoch best_epoch_[i]: retrain for that many epochs
    w_kept = model.net_.layers[0].weight.detach()
    for i, b in enumerate(model.best_epoch_):
        short = RewardEnsemble(**dict(params, n_epochs=int(b) + 1)).fit(train)
        torch.testing.assert_close(short.net_.layers[0].weight.detach()[i], w_kept[i], rtol=0, atol=0)


def test_same_seed_same_weights(data):
    train = data[1].subset(np.arange(64))
    a = RewardEnsemble(n_epochs=2, **SMALL).fit(train)
    b = RewardEnsemble(n_epochs=2, **SMALL).fit(train)
    c = RewardEnsemble(n_epochs=2, **dict(SMALL, random_state=1)).fit(train)
    states = a.net_.state_dict().items(), b.net_.state_dict().values(), c.net_.state_dict().values()
    for (k, va), vb, vc in zip(*states, strict=True):
        assert torch.equal(va, vb), k
        assert not torch.equal(va, vc), k
    # members differ from each other (initialisation and shuffle)
    w = a.net_.layers[0].weight
    assert not torch.equal(w[0], w[1])


def test_vectorized_matches_looped_loss_and_gradients():
    torch.manual_seed(0)
    n_members, batch, length, features = 3, 4, 5, 7
    x = torch.randn(n_members, batch * 2 * length, features)
    mu = torch.tensor([0.0, 1.0, 0.5, 1.0]).expand(n_members, -1)
    for kind in ("exp", "linear"):
        net = EnsembleMLP(n_members, features, (16, 16), kind, torch.Generator().manual_seed(1))
        ret = net(x).reshape(n_members, batch, 2, length).sum(-1)
        losses = preference_loss(ret[..., 0], ret[..., 1], mu, kind).mean(1)
        losses.sum().backward()
        for i in range(n_members):
            seq = net.member(i)
            r = output_activation(seq(x[i]).squeeze(-1), kind).reshape(batch, 2, length).sum(-1)
            loss_i = preference_loss(r[:, 0], r[:, 1], mu[i], kind).mean()
            loss_i.backward()
            torch.testing.assert_close(loss_i, losses[i])
            linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
            for layer, lin in zip(net.layers, linears, strict=True):
                torch.testing.assert_close(lin.weight.grad, layer.weight.grad[i].T)
                torch.testing.assert_close(lin.bias.grad, layer.bias.grad[i, 0])


def test_bradley_terry_forms():
    r1, r2 = torch.tensor([1.0, 3.0]), torch.tensor([3.0, 1.0])
    torch.testing.assert_close(preference_prob(r1, r2, "exp"), torch.sigmoid(r2 - r1))
    torch.testing.assert_close(preference_prob(r1, r2, "linear"), torch.tensor([0.75, 0.25]), atol=1e-5, rtol=0)
    mu = torch.tensor([0.5, 0.5])
    want = -(0.5 * torch.log(torch.tensor([0.75, 0.25])) + 0.5 * torch.log(torch.tensor([0.25, 0.75])))
    torch.testing.assert_close(preference_loss(r1, r2, mu, "linear"), want, atol=1e-5, rtol=0)


# ---------------------------------------------------------------- segment stats, relabeling, persistence
def test_segment_stats_matches_naive_numpy(data, fitted):
    ds = data[0]
    model = fitted["exp"]
    episodes, starts = ds.sample_segments(40, SEG, "all", 3)
    R, u = model.segment_stats(ds, episodes, starts, SEG)
    for j in range(40):
        a = ds.episode_starts[episodes[j]] + starts[j]
        r = model.predict_members(ds.observations[a : a + SEG], ds.actions[a : a + SEG]).astype(np.float64)  # (E, L)
        assert R[j] == pytest.approx(sum(r[:, t].mean() for t in range(SEG)), abs=1e-5)
        assert u[j] == pytest.approx(np.sqrt(sum(np.var(r[:, t]) for t in range(SEG))), abs=1e-5)
    assert u.min() > 0


def test_relabel_none_and_minmax(data, fitted):
    ds = data[0]
    model = fitted["linear"]
    raw = relabel(ds, model, batch_size=77)
    assert raw.shape == (len(ds),) and raw.dtype == np.float32
    np.testing.assert_allclose(raw, model.predict(ds.observations, ds.actions), rtol=1e-6)
    assert raw.min() >= 0 and raw.max() <= 2
    scaled = relabel(ds, model, normalize="minmax")
    assert scaled.min() == 0 and scaled.max() == pytest.approx(1)
    np.testing.assert_allclose(scaled, (raw - raw.min()) / (raw.max() - raw.min()), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"normalize must be None or 'minmax', got 'zscore'"):
        relabel(ds, model, normalize="zscore")


def test_save_load_round_trip(tmp_path, data, fitted):
    ds = data[0]
    model = fitted["exp"]
    path = model.save(tmp_path / "ens.pt")
    loaded = RewardEnsemble.load(path)
    np.testing.assert_array_equal(
        loaded.predict_members(ds.observations, ds.actions), model.predict_members(ds.observations, ds.actions)
    )
    assert loaded.get_params() == model.get_params()
    np.testing.assert_array_equal(loaded.best_epoch_, model.best_epoch_)
    np.testing.assert_array_equal(loaded.history_["train_loss"], model.history_["train_loss"])
    np.testing.assert_array_equal(loaded.val_accuracy_, model.val_accuracy_)
    assert (loaded.obs_dim_, loaded.act_dim_, loaded.n_members_) == (OBS_DIM, ACT_DIM, 3)
    with pytest.raises(FileExistsError, match="already exists"):
        model.save(path, force=False)
    with pytest.raises(ValueError, match=r"observations have 5 features, but the model was fitted with obs_dim=6"):
        loaded.predict(ds.observations[:, :5], ds.actions)
    with pytest.raises(ValueError, match=r"actions have 3 features, but the model was fitted with act_dim=2"):
        loaded.predict(ds.observations, np.zeros((len(ds), 3), np.float32))
    bad = tmp_path / "other.pt"
    torch.save({"format": "something else"}, bad)
    with pytest.raises(DataError, match=r"other\.pt: field 'format': not a RewardEnsemble file"):
        RewardEnsemble.load(bad)
    with pytest.raises(DataError, match=r"missing\.pt: file not found"):
        RewardEnsemble.load(tmp_path / "missing.pt")
    # a model saved on a GPU machine loads on a CPU-only one (with a warning)
    if not torch.cuda.is_available():
        obj = torch.load(path, weights_only=True)
        obj["params"]["device"] = "cuda"
        torch.save(obj, tmp_path / "gpu.pt")
        with pytest.warns(UserWarning, match=r"saved with device='cuda', but CUDA is not available"):
            on_cpu = RewardEnsemble.load(tmp_path / "gpu.pt")
        assert on_cpu.device_ == torch.device("cpu")


def test_normalize_obs_makes_the_fit_independent_of_the_observations_units(tmp_path, data):
    ds, train, _ = data
    # the same episodes with observations in other units (x -> 1000 x + 50), same pairs and labels
    moved = dataclasses.replace(ds, observations=ds.observations * 1000 + 50, next_observations=ds.next_observations)
    fit = lambda d, **kw: RewardEnsemble(kind="exp", n_epochs=5, **SMALL, **kw).fit(copy.copy(train).bind(d))  # noqa: E731
    plain, plain_moved = fit(ds), fit(moved)
    std, std_moved = fit(ds, normalize_obs=True), fit(moved, normalize_obs=True)
    r_std = std.predict(ds.observations, ds.actions)
    # equal up to the std's eps (1e-3 against std ~1)
    np.testing.assert_allclose(std_moved.predict(moved.observations, moved.actions), r_std, atol=1e-2)
    # without it, the units change what is learned: the model of the moved data saturates
    r_plain_moved = plain_moved.predict(moved.observations, moved.actions)
    assert np.abs(r_plain_moved - plain.predict(ds.observations, ds.actions)).max() > 0.1
    assert pearson(moved, std_moved) > pearson(moved, plain_moved) + 0.1
    np.testing.assert_allclose(std.obs_mean_, ds.observations.mean(0), atol=1e-5)
    np.testing.assert_allclose(std.obs_std_, ds.observations.std(0) + 1e-3, atol=1e-5)
    assert plain.obs_mean_ is None and plain.obs_std_ is None
    # predict takes raw observations: the statistics are part of the model and survive save / load
    loaded = RewardEnsemble.load(std.save(tmp_path / "std.pt"))
    np.testing.assert_array_equal(loaded.obs_mean_, std.obs_mean_)
    np.testing.assert_array_equal(loaded.predict(ds.observations, ds.actions), r_std)
    assert loaded.get_params()["normalize_obs"] is True


def test_max_steps_caps_the_gradient_steps_in_whole_epochs(data):
    _, train, _ = data  # 300 pairs: 10 batches of 32 per epoch
    capped = RewardEnsemble(n_epochs=15, max_steps=25, **SMALL).fit(train)
    assert capped.n_epochs_ == 3 and capped.history_["train_loss"].shape == (3, 3)
    # the same run as asking for 3 epochs
    three = RewardEnsemble(n_epochs=3, **SMALL).fit(train)
    for k, v in three.net_.state_dict().items():
        torch.testing.assert_close(capped.net_.state_dict()[k], v, rtol=0, atol=0)
    # a cap above n_epochs' steps changes nothing
    assert RewardEnsemble(n_epochs=2, max_steps=10_000, **SMALL).fit(train).n_epochs_ == 2


# ---------------------------------------------------------------- bad input
def test_unbound_preferences_fail_cleanly(data):
    train = data[1]
    unbound = without_dataset(train)
    with pytest.raises(DataError, match=r"preferences are not bound to an OfflineDataset; call preferences.bind\(dataset\)"):
        RewardEnsemble(**SMALL).fit(unbound)
    with pytest.raises(DataError, match=r"val_preferences are not bound"):
        RewardEnsemble(**SMALL).fit(train, unbound)


def test_nan_observations_fail_cleanly(data, fitted):
    ds = linear_reward_dataset(n_episodes=10)
    prefs = return_prefs(ds, 30, SEG)
    ds.observations[prefs.indices()[0][0, 0], 2] = np.nan  # corrupt a row that a pair uses, after validation
    with pytest.raises(DataError, match=r"field 'observations': contains NaN or inf"):
        RewardEnsemble(n_epochs=1, **SMALL).fit(prefs)
    obs = data[0].observations[:4].copy()
    obs[1, 0] = np.inf
    with pytest.raises(DataError, match=r"field 'observations': contains NaN or inf \(first at index \(1, 0\)\)"):
        fitted["exp"].predict(obs, data[0].actions[:4])


def test_bad_params_and_unfitted():
    with pytest.raises(ValueError, match=r"kind must be one of \('exp', 'linear'\), got 'sigmoid'"):
        RewardEnsemble(kind="sigmoid")._check_params()
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got 0"):
        RewardEnsemble(batch_size=0)._check_params()
    with pytest.raises(ValueError, match="max_steps must be a positive integer or None, got 0"):
        RewardEnsemble(max_steps=0)._check_params()
    with pytest.raises(ValueError, match="normalize_obs must be true or false, got 'yes'"):
        RewardEnsemble(normalize_obs="yes")._check_params()
    with pytest.raises(RuntimeError, match="not fitted yet"):
        RewardEnsemble().predict(np.zeros((1, 6)), np.zeros((1, 2)))


def test_progress_bar_reports_loss_accuracy_and_val_loss_without_changing_the_fit(data, capsys):
    _, train, val = data
    quiet = RewardEnsemble(kind="exp", n_epochs=3, precision="fp32", **SMALL).fit(train, val)
    shown = RewardEnsemble(kind="exp", n_epochs=3, precision="fp32", verbose=1, **SMALL).fit(train, val)
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "3/3" in last and f"val_loss={shown.history_['val_loss'][-1].mean():.4f}" in last
    assert f"loss={shown.history_['train_loss'][-1].mean():.4f}" in last and "acc=" in last
    for a, b in zip(quiet.net_.state_dict().values(), shown.net_.state_dict().values(), strict=True):
        assert torch.equal(a, b)
