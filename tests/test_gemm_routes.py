"""GEMM routes (sb3_pref/gemm.py): route selection, IQL's fused update and the fused reward step on every route
against fp32 MKL (torch) and autograd, and the MKL route's calls being today's torch.bmm calls."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch as th

from sb3_pref import IQL, RewardEnsemble
from sb3_pref import gemm as gemm_mod
from sb3_pref.algos.iql.fused import FusedUpdate
from sb3_pref.algos.iql.policies import VALUE
from sb3_pref.gemm import PER_PRODUCT, ROUTES, bind_bmm, resolve_gemm
from sb3_pref.reward.fused import FusedRewardStep
from sb3_pref.reward.networks import EnsembleMLP, preference_loss

from conftest import linear_reward_dataset, random_transitions, return_prefs

pytestmark = pytest.mark.usefixtures("one_thread")
VARIANTS = (*ROUTES, PER_PRODUCT)


@pytest.fixture(autouse=True)
def _gemm_cache(monkeypatch, tmp_path):
    """Each test times "auto" and "per_product" into a cache of its own, never the user's."""
    monkeypatch.setenv("SB3_PREF_GEMM_CACHE", str(tmp_path / "gemm_cache.json"))
needs_gpu = pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")


# ---------------------------------------------------------------------- selection
def test_route_from_argument_and_environment(monkeypatch):
    monkeypatch.setenv("SB3_PREF_GEMM", "openblas")
    assert resolve_gemm() == "openblas"
    assert resolve_gemm("mkl") == "mkl"  # the argument wins
    monkeypatch.setenv("SB3_PREF_GEMM", " OneDNN ")
    assert resolve_gemm() == "onednn"
    # bf16 and GPU tensors always take torch's own kernels
    assert resolve_gemm("openblas", "cpu", th.bfloat16) == "mkl"
    assert resolve_gemm("openblas", "cuda") == "mkl"
    monkeypatch.setenv("SB3_PREF_GEMM", "blis")
    msg = r"^environment variable SB3_PREF_GEMM must be one of mkl, mkl_mm, openblas, onednn, per_product, auto, got 'blis'$"
    with pytest.raises(ValueError, match=msg):
        resolve_gemm()
    with pytest.raises(ValueError, match=r"^gemm must be one of mkl, mkl_mm, openblas, onednn, per_product, auto, got 'MKL'$"):
        resolve_gemm("MKL")


def test_auto_reads_the_machine_cache_and_writes_it_once(monkeypatch, tmp_path):
    cache = tmp_path / "gemm_routes.json"
    monkeypatch.setenv("SB3_PREF_GEMM_CACHE", str(cache))
    gemm_mod.auto_route.cache_clear()
    try:
        monkeypatch.setattr(gemm_mod, "time_routes", lambda: {"mkl": 3.0, "openblas": 1.0, "onednn": 2.0})
        assert resolve_gemm("auto") == "openblas"
        key = gemm_mod._machine_key()
        entry = json.loads(cache.read_text())[key]
        assert entry["route"] == "openblas" and entry["seconds"] == {"mkl": 3.0, "openblas": 1.0, "onednn": 2.0}
        assert entry["threads"] == th.get_num_threads() == 1
        # a cached choice is used as it is, without timing again (same route on every run of this machine)
        cache.write_text(json.dumps({key: {"route": "onednn"}, "another machine": {"route": "mkl"}}))
        gemm_mod.auto_route.cache_clear()
        monkeypatch.setattr(gemm_mod, "time_routes", lambda: pytest.fail("timed although cached"))
        assert resolve_gemm("auto") == "onednn"
    finally:
        gemm_mod.auto_route.cache_clear()


def test_per_product_times_each_layout_once_and_caches_it(monkeypatch, tmp_path):
    cache = tmp_path / "products.json"
    monkeypatch.setenv("SB3_PREF_GEMM_CACHE", str(cache))
    timed = []

    def fake_times(a, b, out):
        timed.append(gemm_mod.product_layout(a, b, out))
        return {"mkl": 2.0, "onednn": 1.0} if a.shape[1] == 5 else {"mkl": 1.0, "onednn": 2.0}

    monkeypatch.setattr(gemm_mod, "time_product", fake_times)
    a, b = th.randn(2, 5, 4), th.randn(2, 4, 3)
    a2 = th.randn(2, 7, 4)
    assert gemm_mod.product_route(a, b, th.empty(2, 5, 3)) == "onednn"
    assert gemm_mod.product_route(a2, b, th.empty(2, 7, 3)) == "mkl"
    assert gemm_mod.product_route(a, b, th.empty(2, 5, 3)) == "onednn"  # cached: not timed again
    assert timed == ["2x5x4/20.4.1 2x4x3/12.3.1 2x5x3/15.3.1", "2x7x4/28.4.1 2x4x3/12.3.1 2x7x3/21.3.1"]
    entry = json.loads(cache.read_text())[f"{gemm_mod._machine_key()} per_product"]
    assert entry["routes"] == {timed[0]: "onednn", timed[1]: "mkl"} and entry["threads"] == 1
    # the same layout transposed is another layout, timed on its own
    assert gemm_mod.product_route(th.randn(2, 4, 5).transpose(1, 2), b, th.empty(2, 5, 3)) == "onednn"
    assert len(timed) == 3
    # a cache entry that is not a layout table (edited by hand, another version) is timed anew, not trusted
    cache.write_text(json.dumps({f"{gemm_mod._machine_key()} per_product": {"routes": ["onednn"]}}))
    assert gemm_mod.product_route(a, b, th.empty(2, 5, 3)) == "onednn" and len(timed) == 4
    # bf16 and GPU products take torch's kernels untimed
    assert gemm_mod.product_route(a.bfloat16(), b.bfloat16(), th.empty(2, 5, 3, dtype=th.bfloat16)) == "mkl"
    assert len(timed) == 4


def test_time_product_leaves_the_operands_alone():
    a, b, out = th.randn(3, 6, 5), th.randn(3, 5, 4), th.full((3, 6, 4), 7.0)
    a0, b0 = a.clone(), b.clone()
    times = gemm_mod.time_product(a, b, out, repeats=1, budget_s=1e-4)
    assert set(times) == ({*ROUTES} if th.backends.mkldnn.is_available() else {*ROUTES} - {"onednn"})
    assert all(t > 0 for t in times.values())
    assert th.equal(a, a0) and th.equal(b, b0) and th.equal(out, th.full((3, 6, 4), 7.0))
    # a strided output rules out OpenBLAS, which writes into contiguous outputs only
    strided = th.empty(3, 6, 8)[:, :, :4]
    assert "openblas" not in gemm_mod.time_product(a, b, strided, repeats=1, budget_s=1e-4)
    # and so does more than one thread: OpenBLAS's spinning threads would take the cores from torch's
    th.set_num_threads(2)
    try:
        assert set(gemm_mod.time_product(a, b, out, repeats=1, budget_s=1e-4)) == set(times) - {"openblas"}
    finally:
        th.set_num_threads(1)


@pytest.mark.parametrize("route", VARIANTS)
def test_bound_products_on_strided_views(route):
    gen = th.Generator().manual_seed(0)
    a = th.randn(3, 9, 5, generator=gen).transpose(1, 2)  # (3, 5, 9), column-major matrices
    b = th.randn(3, 9, 7, generator=gen)[:, :, :6]  # row stride 7
    out = th.full((3, 5, 6), float("nan"))
    bind_bmm(route, a, b, out)()
    th.testing.assert_close(out, th.bmm(a, b), rtol=1e-5, atol=1e-6)


def test_mkl_route_is_the_plain_torch_bmm_call():
    """The MKL route calls torch.bmm on the same operands as before routes existed (the golden fingerprints of
    tests/data/refactor_fingerprints.json check the end-to-end bytes)."""
    a, b, out = th.randn(2, 3, 4), th.randn(2, 4, 5), th.empty(2, 3, 5)
    fn = bind_bmm("mkl", a, b, out)
    assert isinstance(fn, functools.partial) and fn.func is th.bmm and fn.args == (a, b) and fn.keywords == {"out": out}
    fn()
    assert th.equal(out, th.bmm(a, b))


# ---------------------------------------------------------------------- IQL's fused update
def _iql_grads(route: str):
    model = IQL("MlpPolicy", None, dataset=random_transitions(500, 6, 3), seed=0, precision="fp32",
                policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
    layout = model.policy.fused_
    batch = [x.clone() for x in model._prepare_data().sample()]
    layout.grad.fill_(float("nan"))
    sums = th.zeros(3)
    update = FusedUpdate(layout, len(batch[0]), model.gamma, model.expectile, model.beta, model.max_exp_adv, gemm=route)
    assert update.gemm == route
    update(*batch, sums)
    return sums, th.cat([layout.members(VALUE, 4, grad=True), layout.log_std(grad=True)])


@pytest.mark.parametrize("route", ["mkl_mm", "openblas", "onednn", PER_PRODUCT])
def test_iql_fused_update_on_each_route_matches_mkl(route):
    sums_mkl, grad_mkl = _iql_grads("mkl")
    sums, grad = _iql_grads(route)
    assert th.isfinite(grad).all()
    th.testing.assert_close(sums, sums_mkl, rtol=1e-5, atol=0)
    th.testing.assert_close(grad, grad_mkl, rtol=1e-4, atol=1e-6)
    assert grad_mkl.abs().max() > 1e-3


def test_iql_takes_the_route_of_the_environment(monkeypatch):
    monkeypatch.setenv("SB3_PREF_GEMM", "openblas")
    model = IQL("MlpPolicy", None, dataset=random_transitions(300, 6, 3), seed=0, precision="fp32",
                policy_kwargs={"net_arch": [16, 16]}).learn(5)  # fmt: skip
    assert model._fused_update.gemm == "openblas"


def test_iql_gemm_argument_beats_the_environment_and_survives_save_and_load(monkeypatch, tmp_path):
    monkeypatch.setenv("SB3_PREF_GEMM", "openblas")
    data = random_transitions(300, 6, 3)
    kwargs = {"dataset": data, "seed": 0, "precision": "fp32", "policy_kwargs": {"net_arch": [16, 16]}}
    model = IQL("MlpPolicy", None, gemm="mkl_mm", **kwargs).learn(5)
    assert model.gemm_ == "mkl_mm"
    reference = IQL("MlpPolicy", None, gemm="mkl", **kwargs).learn(5)
    assert reference.gemm_ == "mkl"
    for p, q in zip(model.policy.parameters(), reference.policy.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    model.save(tmp_path / "iql.zip")
    loaded = IQL.load(tmp_path / "iql.zip", dataset=data)
    assert loaded.gemm == "mkl_mm"
    loaded.learn(2)
    assert loaded.gemm_ == "mkl_mm"


def test_iql_rejects_an_unknown_gemm_route():
    with pytest.raises(ValueError) as err:
        IQL("MlpPolicy", None, dataset=random_transitions(50, 6, 3), gemm="blis")
    assert str(err.value) == "gemm must be one of mkl, mkl_mm, openblas, onednn, per_product, auto, got 'blis'"


# ---------------------------------------------------------------------- the fused reward step
def _reward_case(kind: str, seed: int = 0):
    gen = th.Generator().manual_seed(seed)
    e, b, length, n_feat = 3, 8, 5, 7
    net = EnsembleMLP(e, n_feat, (16, 16), kind, gen)
    feats = th.randn(200, n_feat, generator=gen)
    rows = th.randint(0, 200, (e, b, 2, length), generator=gen)
    mu = th.tensor([0.0, 1.0, 0.5, 1.0, 0.0, 0.0, 1.0, 0.5]).expand(e, b)
    return net, feats, rows, mu


def _autograd_step(net, feats, rows, mu, kind):
    e, b, _, length = rows.shape
    ret = net(feats[rows.reshape(e, -1)]).reshape(e, b, 2, length).sum(-1)
    losses = preference_loss(ret[..., 0], ret[..., 1], mu, kind)
    net.zero_grad(set_to_none=True)
    losses.mean(1).sum().backward()
    return losses.detach(), ret.detach(), [p.grad.clone() for p in net.parameters()]


@pytest.mark.parametrize("kind", ["exp", "linear"])
@pytest.mark.parametrize("route", VARIANTS)
def test_fused_reward_step_matches_autograd(kind, route):
    """Losses, returns and every gradient of the hand-written step equal autograd's on the readable step; over
    five Adam steps the weights stay together."""
    net, feats, rows, mu = _reward_case(kind)
    twin = EnsembleMLP(3, 7, (16, 16), kind)
    twin.load_state_dict(net.state_dict())
    step = FusedRewardStep(twin, 5, route)
    assert step.gemm == route
    opt_ref = th.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    opt = th.optim.Adam(twin.parameters(), lr=1e-2, fused=True)
    for i in range(5):
        losses, ret, grads = _autograd_step(net, feats, rows, mu, kind)
        f_losses, f_ret = step(feats, rows, mu)
        th.testing.assert_close(f_losses, losses, rtol=1e-5, atol=1e-6)
        th.testing.assert_close(f_ret, ret, rtol=1e-5, atol=1e-5)
        for g, p in zip(grads, twin.parameters(), strict=True):
            th.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6 * grads[0].abs().max().item())
        if i == 0:
            assert min(g.abs().max() for g in grads) > 1e-4  # every layer gets a real gradient
        opt_ref.step()
        opt.step()
    for p_ref, p in zip(net.parameters(), twin.parameters(), strict=True):
        th.testing.assert_close(p.detach(), p_ref.detach(), rtol=1e-4, atol=1e-5)
    assert not th.equal(net.layers[0].weight, _reward_case(kind)[0].layers[0].weight)  # it trained


@pytest.fixture(scope="module")
def prefs():
    ds = linear_reward_dataset(obs_dim=6, act_dim=2)
    return return_prefs(ds, 200, 10), return_prefs(ds, 100, 10, "val", seed=1)


@pytest.mark.parametrize("kind", ["exp", "linear"])
def test_fused_ensemble_fit_selects_the_same_checkpoints(prefs, kind):
    train, val = prefs
    kw = dict(kind=kind, hidden_sizes=(16, 16), n_members=3, n_epochs=6, random_state=0, precision="fp32")
    ref = RewardEnsemble(**kw).fit(train, val)
    fused = RewardEnsemble(**kw, update="fused", gemm="openblas").fit(train, val)
    assert (ref.update_, ref.gemm_, fused.update_, fused.gemm_) == ("autograd", "mkl", "fused", "openblas")
    np.testing.assert_array_equal(fused.best_epoch_, ref.best_epoch_)
    np.testing.assert_allclose(fused.history_["train_loss"], ref.history_["train_loss"], rtol=1e-4)
    np.testing.assert_allclose(fused.history_["val_loss"], ref.history_["val_loss"], rtol=1e-4)
    assert ref.history_["train_loss"][-1].mean() < ref.history_["train_loss"][0].mean()  # it learned
    obs, act = train.dataset.observations[:50], train.dataset.actions[:50]
    np.testing.assert_allclose(fused.predict(obs, act), ref.predict(obs, act), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", ["exp", "linear"])
def test_fused_bf16_reward_step_rounds_where_autocast_does(kind):
    """In bf16 the hand-written step agrees with autograd's bf16 step (the readable step under autocast) to bf16
    rounding, each step from the same weights; it differs from the fp32 step by more, so bf16 really ran."""
    net, feats, rows, mu = _reward_case(kind)
    twin = EnsembleMLP(3, 7, (16, 16), kind)
    twin.load_state_dict(net.state_dict())
    step = FusedRewardStep(twin, 5, "openblas", precision="bf16")
    assert step.gemm == "mkl"  # bf16 products take torch's own
    low = feats.to(th.bfloat16)
    opt = th.optim.Adam(twin.parameters(), lr=1e-2, fused=True)
    for i in range(3):
        net.load_state_dict(twin.state_dict())
        with th.autocast("cpu", dtype=th.bfloat16):
            losses, ret, grads = _autograd_step(net, low, rows, mu, kind)
        f_losses, f_ret = step(low, rows, mu)
        assert f_losses.dtype == f_ret.dtype == th.float32
        th.testing.assert_close(f_losses, losses, rtol=2e-2, atol=2e-3)
        th.testing.assert_close(f_ret, ret, rtol=2e-2, atol=2e-2)
        for g, p in zip(grads, twin.parameters(), strict=True):
            assert p.grad.dtype == th.float32
            th.testing.assert_close(p.grad, g, rtol=1e-2, atol=1e-2 * g.abs().max().item())
        if i == 0:  # the fp32 step's gradients are 8-16 % away (of each tensor's largest), outside that tolerance
            _, _, grads32 = _autograd_step(net, feats, rows, mu, kind)
            assert max(((a - b).abs().max() / b.abs().max()).item() for a, b in zip(grads32, grads, strict=True)) > 5e-2
        opt.step()


def test_fused_ensemble_fit_in_bf16_trains_like_the_autograd_bf16_fit(prefs):
    train, val = prefs
    kw = dict(kind="linear", hidden_sizes=(16, 16), n_members=3, n_epochs=6, random_state=0, precision="bf16")
    ref = RewardEnsemble(**kw).fit(train, val)
    fused = RewardEnsemble(**kw, update="fused", gemm="openblas").fit(train, val)
    assert (ref.update_, fused.update_, fused.gemm_, fused.precision_) == ("autograd", "fused", "mkl", "bf16")
    np.testing.assert_allclose(fused.history_["train_loss"], ref.history_["train_loss"], rtol=3e-2)
    assert fused.history_["train_loss"][-1].mean() < fused.history_["train_loss"][0].mean()  # it learned
    obs, act = train.dataset.observations[:50], train.dataset.actions[:50]
    assert np.corrcoef(fused.predict(obs, act), ref.predict(obs, act))[0, 1] > 0.99


def test_fused_ensemble_rejects_unknown_updates(prefs):
    with pytest.raises(ValueError, match=r"^the fused reward step runs in fp32 or bf16, got precision 'fp16'$"):
        FusedRewardStep(EnsembleMLP(2, 3, (4,), "linear"), 5, precision="fp16")
    with pytest.raises(ValueError, match=r"^update must be one of autograd, fused, got 'hand'$"):
        RewardEnsemble(update="hand").fit(prefs[0])
    msg = r"^gemm must be one of mkl, mkl_mm, openblas, onednn, per_product, auto, got 'cublas'$"
    with pytest.raises(ValueError, match=msg):
        RewardEnsemble(update="fused", gemm="cublas").fit(prefs[0])


def test_fused_ensemble_survives_save_and_load(prefs, tmp_path):
    model = RewardEnsemble(kind="linear", hidden_sizes=(8,), n_members=2, n_epochs=2, random_state=0,
                           precision="fp32", update="fused", gemm="mkl").fit(prefs[0])  # fmt: skip
    loaded = RewardEnsemble.load(model.save(tmp_path / "r.pt"))
    assert (loaded.update, loaded.update_, loaded.gemm_) == ("fused", "fused", "mkl")
    obs, act = prefs[0].dataset.observations[:20], prefs[0].dataset.actions[:20]
    np.testing.assert_array_equal(loaded.predict(obs, act), model.predict(obs, act))


# ---------------------------------------------------------------------- GPU
@needs_gpu
def test_routes_on_cuda_take_torch_kernels():
    net, feats, rows, mu = _reward_case("exp")
    net, feats, rows, mu = net.cuda(), feats.cuda(), rows.cuda(), mu.cuda()
    step = FusedRewardStep(net, 5, "openblas")
    assert step.gemm == "mkl"
    losses, _, _ = _autograd_step(net, feats, rows, mu, "exp")
    f_losses, _ = step(feats, rows, mu)
    th.testing.assert_close(f_losses, losses, rtol=1e-4, atol=1e-5)
    model = IQL("MlpPolicy", None, dataset=random_transitions(300, 6, 3), seed=0, device="cuda", precision="fp32",
                policy_kwargs={"net_arch": [16, 16]}).learn(5)  # fmt: skip
    assert model._fused_update.gemm == "mkl"
    fitted = RewardEnsemble(hidden_sizes=(8,), n_members=2, n_epochs=1, device="cuda", precision="fp32",
                            update="fused", gemm="openblas")  # fmt: skip
    fitted.fit(return_prefs(linear_reward_dataset(obs_dim=6, act_dim=2), 50, 10))
    assert fitted.gemm_ == "mkl" and fitted.update_ == "fused"


def test_a_route_set_in_the_environment_is_part_of_the_recorded_arithmetic(monkeypatch):
    """A dataset card's ``arithmetic`` (precision.arithmetic) names SB3_PREF_GEMM when it routes the fused SAC
    update's products elsewhere than ``mkl``, so a collection checkpoint does not resume on another route; unset or
    ``mkl``, the record is the one from before routes existed (the committed LiRE-style cards)."""
    from sb3_pref.precision import arithmetic

    monkeypatch.delenv("SB3_PREF_GEMM", raising=False)
    base = arithmetic()
    assert "SB3_PREF_GEMM" not in base
    monkeypatch.setenv("SB3_PREF_GEMM", "mkl")
    assert arithmetic() == base
    monkeypatch.setenv("SB3_PREF_GEMM", "per_product")
    assert arithmetic() == {**base, "SB3_PREF_GEMM": "per_product"}
