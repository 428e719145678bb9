"""sb3_pref.IQL: learning, numerics against the straightforward update, save/load, callbacks, data intake."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure

from sb3_pref import IQL, LearnedRewardWrapper, evaluate
from sb3_pref.algos.common import as_transitions
from sb3_pref.algos.iql.iql import FusedUpdate
from sb3_pref.algos.iql.policies import VALUE
from sb3_pref.algos.iql.reference import ReferenceIQL
from sb3_pref.envs.point import make_point_dataset, make_point_env
from sb3_pref.utils import DataError

from conftest import random_transitions

SMALL = {"net_arch": [32, 32]}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def point_data():
    return make_point_dataset(100, seed=0)


def point_env(point_data, reward_model=None):
    return LearnedRewardWrapper(make_point_env(), reward_model, dataset=point_data)


random_data = random_transitions  # (n, obs_dim=39, act_dim=4, seed=0) -> D4RL-style dict


def test_iql_learns_point_reach(point_data):
    model = IQL("MlpPolicy", point_env(point_data), seed=0, policy_kwargs={"net_arch": [64, 64]})
    before = evaluate(model, make_point_env(), n_episodes=30, seed=1)
    model.learn(1000)
    after = evaluate(model, make_point_env(), n_episodes=30, seed=1)
    assert model.num_timesteps == 1000
    assert after["success_rate"] >= before["success_rate"] + 0.4, (before["success_rate"], after["success_rate"])
    assert after["mean_return"] > before["mean_return"] + 5.0


def test_train_matches_straightforward_iql():
    """Same weights, same batches: the fused update gives CORL's losses and parameters (cosine lr included)."""
    steps = 3
    model = IQL("MlpPolicy", None, dataset=random_data(1000), seed=0, normalize_obs=False, precision="fp32")
    th.manual_seed(1)
    ref = ReferenceIQL(39, 4, max_steps=steps)
    ref.copy_to(model.policy)
    sampler = model._prepare_data()
    state = sampler.generator.get_state()
    batches = []
    for _ in range(steps):
        obs, act, _, next_obs, rew, not_done = sampler.sample()
        batches.append([x.clone() for x in (obs, act, rew, next_obs, 1.0 - not_done)])
    sampler.generator.set_state(state)  # learn() draws the same batches

    model.learn(steps, log_interval=0)
    ref_losses = np.sum([list(ref.update(*b).values()) for b in batches], axis=0)
    np.testing.assert_allclose(model._loss_sums.numpy(), ref_losses, rtol=1e-5)
    pol = model.policy
    pairs = [
        (pol.value_net[0].weight, ref.vf[0].weight),
        (pol.value_net[4].bias, ref.vf[4].bias),
        (pol.actor.mu[2].weight, ref.actor[2].weight),
        (pol.actor.log_std, ref.log_std),
        (pol.critic.net.weights[0][0], ref.q1[0].weight.T),
        (pol.critic.net.weights[2][1], ref.q2[4].weight.T),
        (pol.critic_target.net.weights[1][0], ref.q1_target[2].weight.T),
        (pol.critic_target.net.biases[0][1, 0], ref.q2_target[0].bias),
    ]
    # fused vs. for-loop Adam round differently; 5e-6 is under 2 % of one Adam step (lr 3e-4)
    for ours, theirs in pairs:
        th.testing.assert_close(ours.detach(), theirs.detach(), rtol=1e-5, atol=5e-6)
    # the weights moved, so the comparison is not vacuous
    assert not th.allclose(pol.value_net[0].weight, ReferenceIQL(39, 4).vf[0].weight)


def test_fused_update_matches_autograd_losses():
    """The hand-written update gives autograd's losses and gradients, clamped log std and clipped weights too."""
    model = IQL("MlpPolicy", None, dataset=random_data(500, 6, 3), seed=0, max_exp_adv=1.0, policy_kwargs=SMALL)
    policy, layout = model.policy, model.policy.fused_
    assert layout is not None
    with th.no_grad():
        policy.actor.log_std.copy_(th.tensor([2.5, 0.3, -0.2]))  # the first one is clamped to 2
    batch = [x.clone() for x in model._prepare_data().sample()]

    policy.optimizer.zero_grad()
    losses = model.losses(*batch)
    sum(losses).backward()
    autograd_grad = layout.grad.clone()
    with th.no_grad():
        weights = th.exp(model.beta * (policy.critic_target(batch[2]).min(0).values - policy.value_net(batch[0]).squeeze(-1)))
    assert (weights > model.max_exp_adv).any() and (weights < model.max_exp_adv).any()  # the clip is exercised

    layout.grad.fill_(float("nan"))  # the fused update must overwrite every gradient it owns
    sums = th.zeros(3)
    FusedUpdate(layout, len(batch[0]), model.gamma, model.expectile, model.beta, model.max_exp_adv)(*batch, sums)
    np.testing.assert_allclose(sums.numpy(), th.stack(losses).detach().numpy(), rtol=1e-5)
    owned = layout.members(VALUE, 4, grad=True), layout.log_std(grad=True)
    expected = autograd_grad[-len(owned[0]) - 3 :]
    th.testing.assert_close(th.cat(owned), expected, rtol=1e-5, atol=1e-6)
    assert layout.log_std(grad=True)[0] == 0 and layout.log_std(grad=True)[1:].abs().min() > 0
    assert expected.abs().max() > 1e-3  # gradients are not vacuous


def test_fused_padding_stays_zero_and_unfused_networks_train():
    data = random_data(300, 6, 2)
    model = IQL("MlpPolicy", None, dataset=data, seed=0, policy_kwargs=SMALL).learn(20)
    layout = model.policy.fused_
    first = layout.stacked(VALUE, 4)[0]  # (members, obs + act + 1, hidden): V and the actor ignore actions
    assert first[0, 6:8].abs().max() == 0 and first[3, 6:8].abs().max() == 0 and first[1, 6:8].abs().max() > 0
    last = layout.stacked(VALUE, 4)[-1]  # (members, act, hidden + 1): V and the critics have one output
    assert last[:3, 1:].abs().max() == 0 and last[3, 1:].abs().max() > 0
    # networks of different widths take the autograd update, with the same API
    kwargs = {"net_arch": {"pi": [16, 16], "qf": [32, 32], "vf": [16]}}
    other = IQL("MlpPolicy", None, dataset=data, seed=0, policy_kwargs=kwargs)
    assert other.policy.fused_ is None
    before = [p.detach().clone() for p in other.policy.parameters()]
    other.learn(20)
    assert all(not th.equal(a, b.detach()) for a, b in zip(before, other.policy.parameters(), strict=True))


def test_direct_adam_step_equals_optimizer_step():
    data = random_data(300, 6, 2)
    models = []
    for direct in (True, False):
        model = IQL("MlpPolicy", None, dataset=data, seed=0, policy_kwargs=SMALL)
        model.direct_adam = direct
        models.append(model.learn(30))
    direct, plain = models
    cached = direct._adam_step[1]  # the direct step is what ran, not optimizer.step
    assert cached is not None and cached != direct.policy.optimizer.step and plain._adam_step is None
    for a, b in zip(direct.policy.state_dict().values(), plain.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    for a, b in zip(direct.policy.optimizer.state.values(), plain.policy.optimizer.state.values(), strict=True):
        assert all(th.equal(a[k], b[k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    assert float(direct.policy.optimizer.state[direct.policy.flat_["actor"]]["step"]) == 30
    # after load_state_dict (new state tensors) the cached direct step is rebuilt, not left on the old tensors
    for model in models:
        model.policy.optimizer.load_state_dict(copy.deepcopy(plain.policy.optimizer.state_dict()))
        model.learn(10, reset_num_timesteps=False)
    for a, b in zip(direct.policy.state_dict().values(), plain.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert float(direct.policy.optimizer.state[direct.policy.flat_["actor"]]["step"]) == 40


def test_same_seed_same_policy():
    data = random_data(500, 6, 2)
    actions = []
    for _ in range(2):
        model = IQL("MlpPolicy", None, dataset=data, seed=3, policy_kwargs=SMALL).learn(30)
        actions.append(model.predict(data["observations"][:20], deterministic=True)[0])
    np.testing.assert_array_equal(actions[0], actions[1])
    other = IQL("MlpPolicy", None, dataset=data, seed=4, policy_kwargs=SMALL).learn(30)
    assert not np.allclose(other.predict(data["observations"][:20])[0], actions[0])


def test_save_load_identical_actions_then_set_env(point_data, tmp_path):
    model = IQL("MlpPolicy", point_env(point_data), seed=0, policy_kwargs=SMALL).learn(50)
    obs = point_data.observations[:32]
    path = tmp_path / "iql.zip"
    model.save(path)
    loaded = IQL.load(path, env=None)
    assert loaded.get_env() is None
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    th.testing.assert_close(loaded.policy.obs_mean, model.policy.obs_mean)
    assert not th.allclose(loaded.policy.obs_std, th.ones_like(loaded.policy.obs_std))  # stats were fitted and kept
    assert loaded.tau == 0.005 and loaded.beta == 3.0 and loaded.expectile == 0.7
    loaded.set_env(point_env(point_data))
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 70
    th.testing.assert_close(loaded.policy.obs_mean, model.policy.obs_mean)  # stats not refitted on resume
    again = IQL.load(path, env=point_env(point_data))
    np.testing.assert_array_equal(again.predict(obs)[0], model.predict(obs)[0])


def _state(model) -> dict[str, th.Tensor]:
    """Every tensor training changes: the policy's weights (targets and obs stats included) and Adam's state."""
    out = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for i, state in enumerate(model.policy.optimizer.state.values()):
        out.update({f"adam{i}.{k}": th.as_tensor(v).clone() for k, v in state.items()})
    return out


def test_resume_after_save_load_equals_uninterrupted_training(point_data, tmp_path):
    """save -> load -> learn(k) ends bit for bit where the same learn() calls without the save end (CPU, fp32).

    Uninterrupted means learn(40) then learn(25, reset_num_timesteps=False) in one process: the lr schedules span
    each learn() call, so learn(65) is another run. Before the batch sampler's generator was saved with the model,
    the resumed run replayed the first 25 batches (load reseeds the global RNG from ``seed``) and ended elsewhere."""
    kw = dict(dataset=point_data, seed=0, policy_kwargs=SMALL, batch_size=64, device="cpu", precision="fp32")
    ref = IQL("MlpPolicy", None, **kw).learn(40)
    at_save = _state(ref)
    ref.learn(25, reset_num_timesteps=False)
    expected = _state(ref)

    model = IQL("MlpPolicy", None, **kw).learn(40)
    model.save(tmp_path / "iql.zip")
    del model
    loaded = IQL.load(tmp_path / "iql.zip", device="cpu")
    assert all(th.equal(v, at_save[k]) for k, v in _state(loaded).items())
    loaded.set_dataset(point_data)
    loaded.learn(25, reset_num_timesteps=False)
    assert loaded.num_timesteps == ref.num_timesteps == 65 and loaded._n_updates == 65
    resumed = _state(loaded)
    assert resumed.keys() == expected.keys() and any(k.startswith("adam") for k in resumed)
    assert [k for k in expected if not th.equal(resumed[k], expected[k])] == []
    weights = [k for k in expected if k.startswith("policy.") and ".obs_" not in k]
    assert all(not th.equal(resumed[k], at_save[k]) for k in weights)  # the 25 resumed steps moved every network
    # the streams stay in step: the next batch is the same too
    assert th.equal(loaded._sampler.sample()[0], ref._sampler.sample()[0])
    # another seed trains other weights
    other = IQL("MlpPolicy", None, **{**kw, "seed": 1}).learn(40)
    other.learn(25, reset_num_timesteps=False)
    theirs = _state(other)
    assert all(not th.allclose(theirs[k], expected[k], atol=1e-4) for k in weights)


def test_eval_callback_reports_success_rate_per_gradient_steps(point_data, tmp_path):
    eval_cb = EvalCallback(make_point_env(), n_eval_episodes=3, eval_freq=40, log_path=str(tmp_path), verbose=0)
    model = IQL("MlpPolicy", point_env(point_data), seed=0, policy_kwargs=SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(80, callback=eval_cb, log_interval=0)
    assert list(eval_cb.evaluations_timesteps) == [40, 80]
    assert len(eval_cb.evaluations_successes) == 2
    assert all(len(s) == 3 and set(s) <= {0.0, 1.0} for s in eval_cb.evaluations_successes)
    rows = (tmp_path / "progress.csv").read_text().splitlines()
    col = rows[0].split(",").index("eval/success_rate")
    logged = [float(r.split(",")[col]) for r in rows[1:]]
    assert logged == [float(np.mean(s)) for s in eval_cb.evaluations_successes]
    saved = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(saved["timesteps"], [40, 80])
    assert saved["successes"].shape == (2, 3)


def test_checkpoint_callback_writes_loadable_files(point_data, tmp_path):
    cb = CheckpointCallback(save_freq=25, save_path=str(tmp_path), name_prefix="iql")
    model = IQL("MlpPolicy", point_env(point_data), seed=0, policy_kwargs=SMALL).learn(50, callback=cb)
    files = sorted(p.name for p in tmp_path.glob("*.zip"))
    assert files == ["iql_25_steps.zip", "iql_50_steps.zip"]
    last = IQL.load(tmp_path / "iql_50_steps.zip")
    obs = point_data.observations[:8]
    np.testing.assert_array_equal(last.predict(obs)[0], model.predict(obs)[0])


def test_csv_logger_gets_losses(point_data, tmp_path):
    model = IQL("MlpPolicy", point_env(point_data), seed=0, policy_kwargs=SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(40, log_interval=20)
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert {"train/value_loss", "train/critic_loss", "train/actor_loss", "time/total_timesteps"} <= set(header)
    assert len(lines) == 3
    col = header.index("train/actor_learning_rate")
    assert float(lines[2].split(",")[col]) < float(lines[1].split(",")[col])  # cosine decay on the actor


def test_default_hyperparameters():
    model = IQL("MlpPolicy", None, dataset=random_data(300))
    assert (model.n_steps, model.batch_size, model.gamma, model.tau) == (300_000, 256, 0.99, 0.005)
    assert (model.expectile, model.beta, model.max_exp_adv, model.learning_rate) == (0.7, 3.0, 100.0, 3e-4)
    widths = [m.out_features for m in model.policy.value_net if isinstance(m, th.nn.Linear)]
    assert widths == [256, 256, 1]
    assert [w.shape for w in model.policy.critic.net.weights] == [(2, 43, 256), (2, 256, 256), (2, 256, 1)]


def test_dataset_kwarg_accepts_replay_buffer_and_d4rl_dict(point_data):
    env = make_point_env()
    buf = ReplayBuffer(len(point_data), env.observation_space, env.action_space, device="cpu")
    for i in range(len(point_data)):
        buf.add(
            point_data.observations[i],
            point_data.next_observations[i],
            point_data.actions[i],
            point_data.rewards[i],
            point_data.terminals[i],
            [{}],
        )
    tr = as_transitions(buf)
    np.testing.assert_array_equal(tr["observations"], point_data.observations)
    np.testing.assert_array_equal(tr["terminals"], point_data.terminals.astype(np.float32))
    model = IQL("MlpPolicy", env, dataset=buf, seed=0, policy_kwargs=SMALL).learn(5)
    assert len(model._sampler) == len(point_data)
    # D4RL env.get_dataset() without next_observations: s' = s[i+1], time-limit ends dropped
    d = point_data.get_dataset()
    d.pop("next_observations")
    tr = as_transitions(d)
    keep = ~point_data.timeouts[:-1]
    np.testing.assert_array_equal(tr["next_observations"], point_data.observations[1:][keep])
    assert len(tr["observations"]) == len(point_data) - 1 - int(point_data.timeouts[:-1].sum())


def test_obs_dim_mismatch_is_a_clear_error():
    model = IQL("MlpPolicy", make_point_env(), dataset=random_data(100, obs_dim=5, act_dim=2))
    with pytest.raises(DataError, match=r"dataset observations have width 5 but the env's observation space has shape \(4,\)"):
        model.learn(1)
    model = IQL("MlpPolicy", make_point_env(), dataset=random_data(100, obs_dim=4, act_dim=3))
    with pytest.raises(DataError, match=r"dataset actions have width 3 but the env's action space has shape \(2,\)"):
        model.learn(1)


def test_missing_data_is_a_clear_error():
    with pytest.raises(ValueError, match="has no offline data: the env has no get_dataset"):
        IQL("MlpPolicy", make_point_env()).learn(1)
    data = random_data(50, 4, 2)
    data.pop("terminals")
    with pytest.raises(DataError, match="missing key 'terminals'"):
        IQL("MlpPolicy", make_point_env(), dataset=data).learn(1)
    with pytest.raises(TypeError, match="offline data must be an OfflineDataset"):
        IQL("MlpPolicy", make_point_env(), dataset=[1, 2, 3]).learn(1)


def test_default_zero_grad_keeps_gradients_flowing(point_data):
    """Parameters live in flat buffers; a plain ``optimizer.zero_grad()`` must not cut their gradients off."""
    model = IQL("MlpPolicy", None, dataset=point_data, seed=0, device="cpu", policy_kwargs={"net_arch": [16, 16]})
    policy = model.policy
    before = policy.flat_["actor"].detach().clone()
    policy.optimizer.zero_grad()  # torch's default is set_to_none=True
    loss = sum(p.square().sum() for p in policy.actor.parameters())
    loss.backward()
    assert policy.flat_["actor"].grad.abs().sum() > 0
    policy.optimizer.step()
    assert not th.equal(before, policy.flat_["actor"].detach())
