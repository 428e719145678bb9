"""DPPO: the predictor ranks windows, the contrastive policy improves on the point task, save/load, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_pref.algos.dppo import DPPO
from sb3_pref.algos.dppo.dppo import episode_starts_of_rows
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.evaluation import evaluate
from sb3_pref.utils import DataError

from conftest import reversed_labels, without_dataset

SMALL = {"net_arch": [64, 64], "predictor_arch": [64, 64]}

pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def data() -> tuple:
    ds = make_point_dataset(200, seed=0)
    prefs = ScriptedTeacher(segment_length=10, tie_ratio=0.05).sample(ds, 200, seed=0)
    return ds, prefs


def fmt(result: dict) -> str:
    return f"{result['success_rate']:.2f} / {result['mean_return']:.1f}"


def window_gt(ds, model: DPPO) -> np.ndarray:
    """Mean ground-truth reward of the window ending at every row."""
    rows, mask = model._window_rows(torch.arange(len(ds)), model._window_length())
    r = torch.as_tensor(ds.rewards)[rows]
    return ((r * mask).sum(1) / mask.sum(1)).numpy()


def test_dppo_learns_from_preferences(data):
    ds, prefs = data
    model = DPPO(
        "MlpPolicy",
        make_point_env(),
        preferences=prefs,
        seed=0,
        device="cpu",
        batch_size=128,
        predictor_epochs=50,
        policy_kwargs=SMALL,
    )
    before = evaluate(model, make_point_env(), 30, seed=1)
    model.fit_predictor()
    # the predictor ranks the windows of the data like their ground-truth return
    corr = np.corrcoef(model._windows["score"].numpy(), window_gt(ds, model))[0, 1]
    print(f"\nDPPO predictor: train accuracy {model.predictor_history['accuracy'][-1]:.3f}, window score vs GT r {corr:.3f}")
    assert model.predictor_history["accuracy"][-1] > 0.85
    assert corr > 0.7
    model.learn(700)
    after = evaluate(model, make_point_env(), 30, seed=1)
    assert after["success_rate"] >= before["success_rate"] + 0.25, (before["success_rate"], after["success_rate"])
    # per-episode seeds 1..30 (sb3_pref.evaluate since batching): -42.65 -> -40.21 here; the old protocol (only
    # the first reset seeded) gave -39.79 -> -33.38 on the same model
    assert after["mean_return"] > before["mean_return"] + 2.0, (before["mean_return"], after["mean_return"])
    # reversed labels: the policy is pushed towards the worst windows instead
    flipped = reversed_labels(prefs)
    worse = DPPO(
        "MlpPolicy",
        make_point_env(),
        preferences=flipped,
        seed=0,
        device="cpu",
        batch_size=128,
        predictor_epochs=50,
        policy_kwargs=SMALL,
    ).learn(700)
    reversed_ = evaluate(worse, make_point_env(), 30, seed=1)
    print(f"DPPO point, success / return: untrained {fmt(before)}, trained {fmt(after)}, reversed labels {fmt(reversed_)}")
    assert after["success_rate"] > reversed_["success_rate"] + 0.25


def test_dppo_windows_respect_episodes(data):
    ds, prefs = data
    model = DPPO("MlpPolicy", None, preferences=prefs, device="cpu", predictor_epochs=1, policy_kwargs=SMALL)
    model._prepare_data()
    starts = model._windows["start"].numpy()
    expected = np.repeat(ds.episode_starts[:-1], ds.episode_lengths)
    np.testing.assert_array_equal(starts, expected)
    # DPPO's rule on a plain dict (no episode table) finds the same boundaries
    table = model._sampler.table
    np.testing.assert_array_equal(episode_starts_of_rows(table, ds.obs_dim, ds.act_dim, None).numpy(), expected)
    # the window ending at an episode's 3rd step holds its 3 steps, left-padded and masked
    e = int(ds.episode_starts[np.argmax(ds.episode_lengths >= 10)])
    rows, mask = model._window_rows(torch.tensor([e + 2]), 10)
    np.testing.assert_array_equal(rows[0, -3:].numpy(), [e, e + 1, e + 2])
    assert mask[0].tolist() == [0.0] * 7 + [1.0] * 3


def test_dppo_save_load_and_determinism(data, tmp_path):
    ds, prefs = data
    kwargs = dict(preferences=prefs, seed=4, device="cpu", batch_size=32, predictor_epochs=2, policy_kwargs=SMALL)
    a = DPPO("MlpPolicy", None, **kwargs).learn(30)
    b = DPPO("MlpPolicy", None, **kwargs).learn(30)
    obs = ds.observations[:50]
    act_a, _ = a.predict(obs, deterministic=True)
    np.testing.assert_array_equal(act_a, b.predict(obs, deterministic=True)[0])
    # dropout is a training-time device only: predict() is deterministic
    np.testing.assert_array_equal(act_a, a.predict(obs, deterministic=True)[0])

    a.save(tmp_path / "dppo.zip")
    loaded = DPPO.load(tmp_path / "dppo.zip", device="cpu")
    np.testing.assert_array_equal(act_a, loaded.predict(obs, deterministic=True)[0])
    assert loaded.policy.dropout == 0.25 and loaded.predictor_fitted and loaded.window_length_ == 10
    seg_obs, seg_act = ds.observations[:20].reshape(2, 10, -1), ds.actions[:20].reshape(2, 10, -1)
    np.testing.assert_allclose(loaded.predict_scores(seg_obs, seg_act), a.predict_scores(seg_obs, seg_act))
    # the fitted predictor travels with the model: training resumes on the data alone
    assert loaded.preferences is None and loaded.dataset is None
    loaded.set_dataset(ds)
    loaded.learn(3)
    assert loaded.num_timesteps == 3


def _state(model) -> dict[str, torch.Tensor]:
    """The policy's tensors (actor, predictor, obs stats) and both Adams' states."""
    out = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for name in ("optimizer", "predictor_optimizer"):
        for i, state in enumerate(getattr(model.policy, name).state.values()):
            out.update({f"{name}{i}.{k}": torch.as_tensor(v).clone() for k, v in state.items()})
    return out


def test_dppo_resume_after_save_load_equals_uninterrupted_training(data, tmp_path):
    """save -> load -> learn(k) ends bit for bit where learn(30) then learn(20, reset_num_timesteps=False) without the
    save ends (CPU, fp32), dropout included: the window sampler's generator and the global generator (dropout's)
    are saved and put back. Each run goes start to end before the next starts: models built in between would
    draw from the same global generator."""
    ds, prefs = data
    kw = dict(preferences=prefs, seed=4, device="cpu", batch_size=32, predictor_epochs=2, policy_kwargs=SMALL,
              precision="fp32")  # fmt: skip
    ref = DPPO("MlpPolicy", None, **kw).learn(30)
    at_save = _state(ref)
    ref.learn(20, reset_num_timesteps=False)
    expected = _state(ref)

    model = DPPO("MlpPolicy", None, **kw).learn(30)
    model.save(tmp_path / "dppo.zip")
    del model
    loaded = DPPO.load(tmp_path / "dppo.zip", device="cpu")
    assert loaded.policy.dropout == 0.25
    loaded.set_dataset(ds)
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 50
    resumed = _state(loaded)
    assert resumed.keys() == expected.keys() and any(k.startswith("optimizer") for k in resumed)
    assert [k for k in expected if not torch.equal(resumed[k], expected[k])] == []
    actor = [k for k in expected if k.startswith("policy.actor.")]
    assert actor and all(not torch.equal(resumed[k], at_save[k]) for k in actor)  # the resumed steps trained the actor
    # another seed: another predictor and actor
    other = DPPO("MlpPolicy", None, **{**kw, "seed": 5}).learn(30)
    theirs = _state(other.learn(20, reset_num_timesteps=False))
    networks = [k for k in expected if k.startswith(("policy.actor.", "policy.predictor."))]
    assert all(not torch.allclose(theirs[k], expected[k], atol=1e-4) for k in networks)


def test_dppo_bad_input(data):
    ds, prefs = data
    unbound = without_dataset(prefs)
    with pytest.raises(DataError, match="DPPO: preferences are not bound to an OfflineDataset"):
        DPPO("MlpPolicy", None, preferences=unbound, dataset=ds)
    with pytest.raises(ValueError, match="DPPO has no preferences"):
        DPPO("MlpPolicy", None, dataset=ds, device="cpu").learn(1)
    with pytest.raises(ValueError, match="dropout must be in"):
        DPPO("MlpPolicy", None, preferences=prefs, policy_kwargs={"dropout": 1.0})
    with pytest.raises(ValueError, match="batch_size must be >= 2"):
        DPPO("MlpPolicy", None, preferences=prefs, batch_size=1)
    with pytest.raises(ValueError, match="dist_temperature must be positive"):
        DPPO("MlpPolicy", None, preferences=prefs, dist_temperature=0.0)
    with pytest.raises(RuntimeError, match="the DPPO predictor is not fitted yet"):
        DPPO("MlpPolicy", None, preferences=prefs, device="cpu").predict_scores(np.zeros((1, 10, 4)), np.zeros((1, 10, 2)))


def test_dropout_matches_nn_dropout_in_distribution():
    from sb3_pref.algos.dppo.policies import Dropout

    x = torch.ones(1000, 257, requires_grad=True)  # numel not a multiple of 4
    layer = Dropout(0.25)
    torch.manual_seed(0)
    y = layer(x)
    kept = (y != 0).float().mean().item()
    assert abs(kept - 0.75) < 0.005
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1 / 0.75))  # inverted scaling, as nn.Dropout
    y.sum().backward()
    assert torch.equal(x.grad, y.detach())  # the gradient flows through kept elements only
    torch.manual_seed(0)
    assert torch.equal(layer(x), y)  # seeded by the global generator
    layer.eval()
    assert layer(x) is x
    with pytest.raises(ValueError, match=r"dropout probability must be in \[0, 1\), got 1.0"):
        Dropout(1.0)
