"""IPL: learns from preferences alone on the point task, round-trips through save/load, fails cleanly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_pref.algos.ipl import IPL
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.data.teacher import ScriptedTeacher
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.evaluation import evaluate
from sb3_pref.utils import DataError

from conftest import reversed_labels, without_dataset

SMALL = {"net_arch": [64, 64]}

pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def data() -> tuple:
    ds = make_point_dataset(200, seed=0)
    # 10-step segments (half the point episodes are shorter than 25); tie rule scaled to the task's rewards
    prefs = ScriptedTeacher(segment_length=10, tie_ratio=0.05).sample(ds, 200, seed=0)
    return ds, prefs


def fmt(result: dict) -> str:
    return f"{result['success_rate']:.2f} / {result['mean_return']:.1f}"


def test_ipl_learns_from_preferences(data):
    ds, prefs = data
    model = IPL("MlpPolicy", make_point_env(), preferences=prefs, seed=0, device="cpu", policy_kwargs=SMALL)
    before = evaluate(model, make_point_env(), 30, seed=1)
    model.learn(1500)
    after = evaluate(model, make_point_env(), 30, seed=1)
    # same data, same steps, labels reversed: the preferences (not behaviour cloning) drive the improvement
    flipped = IPL("MlpPolicy", make_point_env(), preferences=reversed_labels(prefs), seed=0, device="cpu", policy_kwargs=SMALL)
    flipped.learn(1500)
    worse = evaluate(flipped, make_point_env(), 30, seed=1)
    print(f"\nIPL point, success / return: untrained {fmt(before)}, trained {fmt(after)}, reversed labels {fmt(worse)}")
    # return is the robust signal (trained -8.7 to -11.2 over seeds 0-2 against -42.7 untrained); success
    # within 0.1 of the goal is stricter (0.40 to 0.63)
    assert after["mean_return"] > before["mean_return"] + 20.0, (before["mean_return"], after["mean_return"])
    assert after["success_rate"] >= before["success_rate"] + 0.15, (before["success_rate"], after["success_rate"])
    assert after["mean_return"] > worse["mean_return"] + 10.0, (worse["mean_return"], after["mean_return"])
    # the implicit reward Q - gamma V recovers the task's reward ordering
    r = model.implicit_reward(ds.observations, ds.actions, ds.next_observations, ds.terminals)
    corr = np.corrcoef(r, ds.rewards)[0, 1]
    print(f"IPL implicit reward vs GT reward: Pearson {corr:.3f}")
    assert corr > 0.4


def test_ipl_save_load_and_determinism(data, tmp_path):
    ds, prefs = data
    # original + "augmented" rows (another source) are one PreferenceDataset: IPL takes either
    extra = ScriptedTeacher(segment_length=10, tie_ratio=0.05).sample(ds, 40, seed=5)
    mixed = prefs.concat(
        PreferenceDataset(
            extra.episode_1, extra.start_1, extra.episode_2, extra.start_2, extra.mu, 10, source="aug:cuda", dataset=ds
        )
    )
    a = IPL("MlpPolicy", None, preferences=mixed, seed=3, device="cpu", policy_kwargs=SMALL, batch_size=64).learn(60)
    b = IPL("MlpPolicy", None, preferences=mixed, seed=3, device="cpu", policy_kwargs=SMALL, batch_size=64).learn(60)
    obs = ds.observations[:50]
    act_a, _ = a.predict(obs, deterministic=True)
    np.testing.assert_array_equal(act_a, b.predict(obs, deterministic=True)[0])

    a.save(tmp_path / "ipl.zip")
    loaded = IPL.load(tmp_path / "ipl.zip", device="cpu")
    np.testing.assert_array_equal(act_a, loaded.predict(obs, deterministic=True)[0])
    assert loaded.preference_batch_size == 8 and loaded.chi2_coeff == 0.5
    assert torch.equal(loaded.policy.obs_mean, a.policy.obs_mean)
    np.testing.assert_allclose(
        loaded.implicit_reward(obs, ds.actions[:50], ds.next_observations[:50]),
        a.implicit_reward(obs, ds.actions[:50], ds.next_observations[:50]),
    )
    # the saved file holds neither the preferences nor the dataset; training resumes once they are given back
    assert loaded.preferences is None and loaded.dataset is None
    with pytest.raises(ValueError, match="IPL has no offline data"):
        loaded.learn(5)
    loaded.set_dataset(ds)
    with pytest.raises(ValueError, match=r"IPL has no preferences: pass preferences=\.\.\. or call set_preferences"):
        loaded.learn(5)
    loaded.set_preferences(prefs)
    loaded.learn(5)
    assert loaded.num_timesteps == 5


def _state(model) -> dict[str, torch.Tensor]:
    """The policy's tensors (weights, targets, obs stats) and Adam's state."""
    out = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for i, state in enumerate(model.policy.optimizer.state.values()):
        out.update({f"adam{i}.{k}": torch.as_tensor(v).clone() for k, v in state.items()})
    return out


def test_ipl_resume_after_save_load_equals_uninterrupted_training(data, tmp_path):
    """save -> load -> learn(k) ends bit for bit where learn(40) then learn(25, reset_num_timesteps=False) without the
    save ends (CPU, fp32): both batch streams (replay transitions and preference pairs) continue where they were."""
    ds, prefs = data
    kw = dict(preferences=prefs, seed=3, device="cpu", policy_kwargs=SMALL, batch_size=64, precision="fp32")
    ref = IPL("MlpPolicy", None, **kw).learn(40)
    at_save = _state(ref)
    ref.learn(25, reset_num_timesteps=False)
    expected = _state(ref)

    model = IPL("MlpPolicy", None, **kw).learn(40)
    model.save(tmp_path / "ipl.zip")
    del model
    loaded = IPL.load(tmp_path / "ipl.zip", device="cpu")
    loaded.set_dataset(ds)
    loaded.set_preferences(prefs)
    loaded.learn(25, reset_num_timesteps=False)
    assert loaded.num_timesteps == 65
    resumed = _state(loaded)
    assert resumed.keys() == expected.keys() and any(k.startswith("adam") for k in resumed)
    assert [k for k in expected if not torch.equal(resumed[k], expected[k])] == []
    weights = [k for k in expected if k.startswith("policy.") and ".obs_" not in k]
    assert all(not torch.equal(resumed[k], at_save[k]) for k in weights)  # the resumed steps trained every network
    assert torch.equal(loaded._segments.sample()[-1], ref._segments.sample()[-1])  # the streams are still in step
    # another seed: other weights
    other = IPL("MlpPolicy", None, **{**kw, "seed": 4}).learn(40)
    theirs = _state(other.learn(25, reset_num_timesteps=False))
    assert all(not torch.allclose(theirs[k], expected[k], atol=1e-4) for k in weights)


def test_ipl_bad_input(data):
    ds, prefs = data
    unbound = without_dataset(prefs)
    with pytest.raises(DataError, match="IPL: preferences are not bound to an OfflineDataset"):
        IPL("MlpPolicy", None, preferences=unbound, dataset=ds)
    with pytest.raises(TypeError, match="IPL: preferences must be a PreferenceDataset, got dict"):
        IPL("MlpPolicy", None, preferences={"mu": [1]}, dataset=ds)
    with pytest.raises(ValueError, match="chi2_coeff must be positive, got 0"):
        IPL("MlpPolicy", None, preferences=prefs, chi2_coeff=0)
    with pytest.raises(ValueError, match=r"subsample_size must be in \[1, 10\]"):
        IPL("MlpPolicy", None, preferences=prefs, subsample_size=11, device="cpu").learn(1)
    # preferences into a dataset of another width than the transitions
    other = make_point_dataset(20, seed=1)
    wide = type(other)(
        observations=np.pad(other.observations, ((0, 0), (0, 1))),
        actions=other.actions,
        rewards=other.rewards,
        next_observations=np.pad(other.next_observations, ((0, 0), (0, 1))),
        terminals=other.terminals,
        timeouts=other.timeouts,
        successes=other.successes,
        episode_starts=other.episode_starts,
    )
    wide_prefs = ScriptedTeacher(segment_length=5, tie_ratio=0.05).sample(wide, 10, seed=0)
    model = IPL("MlpPolicy", None, preferences=wide_prefs, dataset=ds, device="cpu")
    with pytest.raises(DataError, match="IPL: the preferences' dataset has obs_dim=5"):
        model.learn(1)


def test_ipl_subsample_runs(data):
    _, prefs = data
    model = IPL("MlpPolicy", None, preferences=prefs, subsample_size=4, seed=0, device="cpu", policy_kwargs=SMALL)
    model.learn(20)
    assert model._segments is not None and model._segments.length == 4
    assert np.isfinite(model._loss_sums.numpy()).all()


def test_ipl_steps_v_first_and_uses_the_updated_v(data):
    """The reference IPL_IQL.train_step updates V, then computes the Q (preference + chi2) and actor losses with
    the updated V. One train(1) step on a tiny batch: the losses it records equal a computation with V after its
    Adam step, and differ from one with V before it."""
    _, prefs = data
    kw = dict(preferences=prefs, seed=0, device="cpu", policy_kwargs=SMALL, batch_size=16, preference_batch_size=2)
    kw.update(learning_rate=1e-2, precision="fp32")  # a large step, so that V before and after differ clearly
    model = IPL("MlpPolicy", None, **kw)
    ref = IPL("MlpPolicy", None, **kw)  # same seed: the weights model starts from
    batches = []
    for smp in (model._prepare_data(), model._prepare_preferences()):

        def record(sample=smp.sample):
            batches.append(tuple(t.clone() for t in sample()))  # the replay sampler's views are overwritten
            return batches[-1]

        smp.sample = record
    model.train(1, batch_size=16)
    assert len(batches) == 2 and model.policy.optimizer.param_groups[0]["name"] == "value"

    (obs_r, act_r, _, next_r, _, not_done_r), (obs_p, act_p, next_p, not_done_p, mu) = batches
    obs, actions = torch.cat([obs_p, obs_r]), torch.cat([act_p, act_r])
    next_obs, discount = torch.cat([next_p, next_r]), model.gamma * torch.cat([not_done_p, not_done_r])
    n_pref, length, c = len(obs_p), model._segments.length, model.chi2_coeff
    pol = ref.policy

    @torch.no_grad()
    def losses() -> torch.Tensor:
        """(value, preference, chi2, actor) losses from ref's networks: Q, target Q and actor from before the step."""
        obs_act = torch.cat([obs, actions], 1)
        target_q = pol.critic_target(obs_act).min(0).values
        adv = target_q - pol.value_net(obs).squeeze(-1)
        value = model._mix(torch.where(adv < 0, 1 - model.expectile, model.expectile) * adv.square(), n_pref)
        q_lim = 1.0 / (c * (1.0 - discount))
        next_v = torch.maximum(torch.minimum(pol.value_net(next_obs).squeeze(-1), q_lim), -q_lim)
        reward = pol.critic(obs_act) - discount * next_v
        r = reward[:, :n_pref].view(2, -1, 2, length).sum(-1)
        pref = torch.nn.functional.binary_cross_entropy_with_logits(r[..., 1] - r[..., 0], mu.expand(2, -1))
        chi2 = c * model._mix(reward.square().mean(0), n_pref)
        weights = torch.exp(model.beta * adv).clamp(max=model.max_exp_adv)
        actor = model._mix(-weights * pol.actor.log_prob(obs, actions), n_pref)
        return torch.stack([value, pref, chi2, actor])

    got = model._loss_sums
    with_v_before = losses()
    pol.value_net.load_state_dict(model.policy.value_net.state_dict())  # V after model's optimizer step
    with_v_after = losses()
    # the value loss is V's own (before its step); Q, chi2 and actor losses see the updated V
    torch.testing.assert_close(got[0], with_v_before[0], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(got[1:], with_v_after[1:], rtol=1e-5, atol=1e-6)
    assert ((got[1:] - with_v_before[1:]).abs() > 1e-4 * with_v_before[1:].abs()).all(), (got, with_v_before)
    # V moved by one Adam step of its loss alone; Q and the actor moved too (their own step)
    start = IPL("MlpPolicy", None, **kw).policy.state_dict()
    moved = {k for k, v in model.policy.state_dict().items() if not torch.equal(v, start[k])}
    assert {k.split(".")[0] for k in moved} >= {"value_net", "critic", "actor"}


@pytest.mark.parametrize("activation", ["relu", "tanh"])  # fused layout (V before the critics) and flat buffers (after)
def test_ipl_loads_the_optimizer_state_of_models_saved_with_v_in_the_critics_group(data, activation):
    """IPL models saved before V had its own optimizer group hold IQL's two groups (critics + V in one buffer,
    actor); loading splits Adam's moments where the buffer splits."""
    _, prefs = data
    policy_kwargs = {**SMALL, "activation_fn": torch.nn.ReLU if activation == "relu" else torch.nn.Tanh}
    kw = dict(preferences=prefs, seed=3, device="cpu", policy_kwargs=policy_kwargs, batch_size=64, precision="fp32")
    a = IPL("MlpPolicy", None, **kw).learn(5)
    assert (a.policy.fused_ is not None) == (activation == "relu")
    new = a.policy.optimizer.state_dict()
    (value, critic, actor), state = new["param_groups"], new["state"]
    value_first = a.policy.fused_ is not None
    legacy_state = {
        0: {
            k: v if v.dim() == 0 else torch.cat([v, state[1][k]] if value_first else [state[1][k], v])
            for k, v in state[0].items()
        },
        1: state[2],
    }
    legacy = {"state": legacy_state, "param_groups": [{**critic, "params": [0]}, {**actor, "params": [1]}]}
    b = IPL("MlpPolicy", None, **{**kw, "seed": 4})
    b.set_parameters({"policy": a.policy.state_dict(), "policy.optimizer": legacy})
    loaded = b.policy.optimizer.state_dict()
    assert [g["name"] for g in loaded["param_groups"]] == ["value", "critic", "actor"]
    assert [g["lr"] for g in loaded["param_groups"]] == [g["lr"] for g in new["param_groups"]]
    for i in range(3):
        assert state[i].keys() == loaded["state"][i].keys()
        assert all(torch.equal(state[i][k], loaded["state"][i][k]) for k in state[i])
    assert value["params"] == [0]
