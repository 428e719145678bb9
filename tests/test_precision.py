"""Mixed precision: "auto"'s choice, fp32 unchanged, bf16 close to fp32 on small problems, every model accepts it.

Tolerances: bf16 keeps 8 mantissa bits (relative rounding 2^-9 = 0.2 %), so one bf16 forward differs from fp32 by
about 1e-2 relative after two 256-wide layers; the fused and the autograd bf16 IQL paths round at the same points
and agree to about 1e-2 on losses and gradients.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_pref import IPL, IQL, PTReward, RewardEnsemble, ScriptedTeacher
from sb3_pref import precision as P
from sb3_pref.algos.dppo.dppo import DPPO
from sb3_pref.algos.iql.iql import FusedUpdate
from sb3_pref.algos.iql.policies import VALUE
from sb3_pref.envs.point import make_point_dataset


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def labels():
    ds = make_point_dataset(n_episodes=60, seed=0, terminate_on_success=False)
    return ScriptedTeacher(segment_length=10).sample(ds, n_pairs=120, segment_length=10, seed=0)


# ---------------------------------------------------------------------------------------------- "auto"
def test_auto_follows_the_cpu_flags(monkeypatch):
    monkeypatch.setattr(P.torch.backends.mkldnn, "is_available", lambda: True)
    for flags, expected in ((("avx2", "amx_bf16"), "bf16"), (("avx512f", "avx512_bf16"), "bf16"), (("avx2", "fma"), "fp32")):
        monkeypatch.setattr(P, "_cpu_flags", lambda flags=flags: frozenset(flags))
        assert P.resolve_precision("auto", "cpu") == expected
        assert P.resolve_precision("fp32", "cpu") == "fp32" and P.resolve_precision("bf16", "cpu") == "bf16"
    monkeypatch.setattr(P, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    monkeypatch.setattr(P.torch.backends.mkldnn, "is_available", lambda: False)  # no oneDNN: no fast bf16 kernels
    assert P.resolve_precision("auto", "cpu") == "fp32"


def test_auto_on_cuda_asks_the_gpu(monkeypatch):
    monkeypatch.setattr(P.torch.cuda, "is_available", lambda: True)
    for supported, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(P.torch.cuda, "is_bf16_supported", lambda including_emulation=True, s=supported: s)
        assert P.resolve_precision("auto", "cuda") == expected


def test_unknown_precision_is_a_clear_error(labels, random_data):
    with pytest.raises(ValueError, match=r"precision must be one of fp32, bf16, auto, got 'fp16'"):
        RewardEnsemble(precision="fp16").fit(labels)
    with pytest.raises(ValueError, match=r"precision must be one of fp32, bf16, auto, got 'half'"):
        IQL("MlpPolicy", None, dataset=random_data(50, 6, 3), precision="half")


# ---------------------------------------------------------------------------------------------- reward models
def _weights(model) -> list[th.Tensor]:
    return [v.detach().clone() for v in model.net_.state_dict().values()]


def test_reward_ensemble_bf16_is_close_to_fp32_and_fp32_is_deterministic(labels):
    kw = dict(kind="exp", n_members=3, n_epochs=3, hidden_sizes=(64, 64), random_state=0)
    a = RewardEnsemble(precision="fp32", **kw).fit(labels)
    b = RewardEnsemble(precision="fp32", **kw).fit(labels)
    assert a.precision_ == "fp32" and all(th.equal(x, y) for x, y in zip(_weights(a), _weights(b), strict=True))
    c = RewardEnsemble(precision="bf16", **kw).fit(labels)
    assert c.precision_ == "bf16"
    assert any(not th.equal(x, y) for x, y in zip(_weights(a), _weights(c), strict=True))  # bf16 really ran
    ds = labels.dataset
    ra, rc = a.predict(ds.observations, ds.actions), c.predict(ds.observations, ds.actions)
    assert np.corrcoef(ra, rc)[0, 1] > 0.99
    np.testing.assert_allclose(rc, ra, atol=0.05)
    # the per-epoch training loss curves agree to about 1 %
    np.testing.assert_allclose(c.history_["train_loss"], a.history_["train_loss"], rtol=0.02)
    assert abs(a.train_accuracy_mean_ - c.train_accuracy_mean_) <= 0.05


def test_bf16_forward_keeps_the_output_layer_in_fp32(labels):
    model = RewardEnsemble(kind="linear", n_members=2, n_epochs=1, hidden_sizes=(32,), random_state=0).fit(labels)
    x = th.randn(50, model.n_features_in_)
    with th.autocast("cpu", dtype=th.bfloat16):
        out = model.net_(x)
    assert out.dtype == th.float32
    np.testing.assert_allclose(out.detach().numpy(), model.net_(x).detach().numpy(), atol=2e-2)


def test_bf16_output_layer_as_a_broadcast_sum_matches_the_one_column_product_and_fp32_is_untouched():
    from sb3_pref.reward.networks import EnsembleMLP

    net = EnsembleMLP(3, 7, (32, 32), kind="linear", generator=th.Generator().manual_seed(0))
    x = th.randn(3, 40, 7, generator=th.Generator().manual_seed(1))
    out = net.layers[-1]

    def reference(z):  # what the bf16 forward ran before: the hidden layers in bf16, the one-column bmm in fp32
        for layer in net.layers[:-1]:
            z = th.relu(layer(z))
        return 1.0 + th.tanh(P.in_fp32(out, z).squeeze(-1))

    grads = []
    for forward in (net, reference):
        net.zero_grad()
        with th.autocast("cpu", dtype=th.bfloat16):
            y = forward(x)
        assert y.dtype == th.float32 and y.shape == (3, 40)
        (y * th.linspace(-1, 1, 40)).sum().backward()
        grads.append((y.detach(), [p.grad.clone() for p in net.parameters()]))
    (y_new, g_new), (y_ref, g_ref) = grads
    th.testing.assert_close(y_new, y_ref, rtol=1e-5, atol=1e-6)  # the same fp32 numbers, summed in another order
    for a, b in zip(g_new, g_ref, strict=True):  # the hidden layers' bf16 gradients round alike from there
        th.testing.assert_close(a, b, rtol=2e-2, atol=2e-3)
    # fp32 (no autocast): exactly the one-column product, as before
    z = x
    for layer in net.layers[:-1]:
        z = th.relu(layer(z))
    assert th.equal(net(x), 1.0 + th.tanh(th.baddbmm(out.bias, z, out.weight).squeeze(-1)))


def test_precision_round_trips_through_save_load(labels, tmp_path):
    model = RewardEnsemble(n_members=2, n_epochs=1, hidden_sizes=(16,), random_state=0, precision="bf16").fit(labels)
    loaded = RewardEnsemble.load(model.save(tmp_path / "m.pt"))
    assert loaded.precision == "bf16" and loaded.precision_ == "bf16"
    ds = labels.dataset
    np.testing.assert_array_equal(loaded.predict(ds.observations, ds.actions), model.predict(ds.observations, ds.actions))


def test_pt_bf16_trains_close_to_fp32(labels):
    kw = dict(n_layers=1, embed_dim=32, n_epochs=2, batch_size=16, random_state=0)
    a = PTReward(precision="fp32", **kw).fit(labels)
    b = PTReward(precision="bf16", **kw).fit(labels)
    assert a.precision_ == "fp32" and b.precision_ == "bf16"
    ds = labels.dataset
    ra, rb = a.predict(ds.observations[:500], ds.actions[:500]), b.predict(ds.observations[:500], ds.actions[:500])
    assert not np.array_equal(ra, rb)
    assert np.corrcoef(ra, rb)[0, 1] > 0.95


# ---------------------------------------------------------------------------------------------- IQL
def test_fused_bf16_update_matches_autograd_bf16_and_is_close_to_fp32(random_data):
    small = {"net_arch": [64, 64]}
    model = IQL("MlpPolicy", None, dataset=random_data(500, 6, 3), seed=0, policy_kwargs=small, precision="fp32")
    policy, layout = model.policy, model.policy.fused_
    batch = [x.clone() for x in model._prepare_data().sample()]

    def autograd(precision: str) -> tuple[np.ndarray, th.Tensor]:
        policy.optimizer.zero_grad()
        with P.autocast(precision, "cpu"):
            losses = model.losses(*batch)
        sum(losses).backward()
        return th.stack(losses).detach().numpy(), layout.grad.clone()

    def fused(precision: str) -> tuple[np.ndarray, th.Tensor]:
        layout.grad.fill_(float("nan"))
        sums = th.zeros(3)
        update = FusedUpdate(layout, len(batch[0]), model.gamma, model.expectile, model.beta, model.max_exp_adv, precision)
        update(*batch, sums)
        return sums.numpy(), layout.grad.clone()

    owned = slice(VALUE * layout.member_size, None)
    loss32, grad32 = autograd("fp32")
    loss16, grad16 = autograd("bf16")
    floss16, fgrad16 = fused("bf16")
    floss32, fgrad32 = fused("fp32")
    np.testing.assert_allclose(floss32, loss32, rtol=1e-5)  # fp32 is the exact path
    th.testing.assert_close(fgrad32[owned], grad32[owned], rtol=1e-5, atol=1e-6)
    assert not np.array_equal(floss16, floss32)
    np.testing.assert_allclose(floss16, loss16, rtol=1e-2)
    np.testing.assert_allclose(floss16, loss32, rtol=3e-2)
    scale = grad32[owned].abs().max()
    assert (fgrad16[owned] - grad16[owned]).abs().max() < 0.02 * scale
    assert (fgrad16[owned] - grad32[owned]).abs().max() < 0.05 * scale
    assert th.isfinite(fgrad16[owned]).all()


def test_iql_bf16_learns_like_fp32_on_the_same_seed(random_data):
    data = random_data(2000, obs_dim=8, act_dim=2)
    models = {p: IQL("MlpPolicy", None, dataset=data, seed=1, policy_kwargs={"net_arch": [64, 64]}, precision=p).learn(300)
              for p in ("fp32", "bf16")}  # fmt: skip
    assert models["bf16"].precision_ == "bf16"
    obs = th.as_tensor(data["observations"][:200])
    with th.no_grad():
        a32, a16 = (m.policy.actor(m.policy.normalize_obs(obs)) for m in models.values())
        q32, q16 = (m.policy.critic(th.cat([m.policy.normalize_obs(obs), th.as_tensor(data["actions"][:200])], 1))
                    for m in models.values())  # fmt: skip
    assert not th.equal(a32, a16)
    assert (a32 - a16).abs().mean() < 0.05
    assert np.corrcoef(q32.flatten(), q16.flatten())[0, 1] > 0.98


def test_iql_autograd_path_runs_in_bf16(random_data):
    small = {"net_arch": [32, 32]}
    model = IQL("MlpPolicy", None, dataset=random_data(300, 6, 3), seed=0, policy_kwargs=small, precision="bf16")
    model.fused_update = False
    before = model.policy.flat_["actor"].detach().clone()
    model.learn(10)
    assert not th.equal(before, model.policy.flat_["actor"].detach()) and th.isfinite(model.policy.flat_["actor"]).all()


# ---------------------------------------------------------------------------------------------- IPL and DPPO
def test_ipl_and_dppo_accept_bf16(labels):
    ds = labels.dataset
    for cls, kw in ((IPL, {"n_steps": 20}), (DPPO, {"n_steps": 4, "predictor_epochs": 1})):
        models = {}
        for precision in ("fp32", "bf16"):
            model = cls("MlpPolicy", None, preferences=labels, dataset=ds, seed=0, precision=precision,
                        policy_kwargs={"net_arch": [32, 32]}, **kw)  # fmt: skip
            models[precision] = model.learn()
            assert model.precision_ == precision
        obs = ds.observations[:100]
        a32, a16 = models["fp32"].predict(obs)[0], models["bf16"].predict(obs)[0]
        assert np.isfinite(a16).all() and not np.array_equal(a32, a16), cls.__name__
        assert np.abs(a32 - a16).mean() < 0.1, cls.__name__


# ---------------------------------------------------------------------------------------------- the GPU path
@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_device_trains_in_both_precisions(labels, random_data):
    for precision in ("fp32", "bf16"):
        model = RewardEnsemble(n_members=2, n_epochs=2, hidden_sizes=(32,), device="cuda", precision=precision,
                               random_state=0).fit(labels)  # fmt: skip
        assert model.precision_ == precision and next(model.net_.parameters()).is_cuda
        assert np.isfinite(model.predict(labels.dataset.observations[:10], labels.dataset.actions[:10])).all()
        iql = IQL("MlpPolicy", None, dataset=random_data(500, 6, 3), seed=0, device="cuda", precision=precision,
                  policy_kwargs={"net_arch": [32, 32]}).learn(20)  # fmt: skip
        assert iql.precision_ == precision and th.isfinite(iql.policy.flat_["actor"]).all()
