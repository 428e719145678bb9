"""The fused SAC update (sb3_pref.algos.sac) against stable_baselines3.SAC.train(): losses, weights, save/load,
determinism, and collect_dataset's SAC path using it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC as SB3SAC
from stable_baselines3.common.logger import configure

from sb3_pref.algos.sac import SAC, fused_unsupported_reason

LOSS_KEYS = ("train/ent_coef", "train/ent_coef_loss", "train/critic_loss", "train/actor_loss")


class _Box(gym.Env):
    """Spaces only (the buffer is filled by hand); MetaWorld's widths."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(39, np.float32), {}

    def step(self, action):
        return np.zeros(39, np.float32), 0.0, False, False, {}


def _model(cls: type, n: int = 500, **kw):
    kw = {"policy_kwargs": {"net_arch": [32, 24]}, **kw}
    model = cls("MlpPolicy", _Box(), seed=0, device="cpu", buffer_size=n, **kw)
    model.set_logger(configure(None, [""]))
    rng, rb = np.random.default_rng(1), model.replay_buffer
    rb.observations[:] = rng.standard_normal(rb.observations.shape)
    rb.next_observations[:] = rng.standard_normal(rb.next_observations.shape)
    rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape)
    rb.rewards[:] = rng.uniform(0, 10, rb.rewards.shape)
    rb.dones[:] = rng.random(rb.dones.shape) < 0.2
    rb.full = True
    return model


def _train(model, seed: int, gradient_steps: int = 1, batch_size: int = 64) -> dict[str, float]:
    """One ``train()`` call with the numpy (batch indices) and torch (actor noise) RNGs at ``seed``."""
    np.random.seed(seed)
    th.manual_seed(seed)
    model.train(gradient_steps, batch_size)
    return {k: model.logger.name_to_value[k] for k in LOSS_KEYS if k in model.logger.name_to_value}


def _weights(model) -> dict[str, th.Tensor]:
    out = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    if model.log_ent_coef is not None:
        out["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return out


@pytest.mark.parametrize(
    "kw",
    [
        {},  # collect.py's setting: ent_coef 'auto', 2 critics, target update every step
        {"ent_coef": 0.2, "policy_kwargs": {"net_arch": [16, 16], "n_critics": 1}},
        {"ent_coef": "auto_0.3", "target_update_interval": 2, "tau": 0.05, "gamma": 0.9,
         "policy_kwargs": {"net_arch": {"pi": [24], "qf": [16, 8, 8]}, "n_critics": 3}},
    ],
    ids=["default", "fixed-ent-coef-1-critic", "3-critics-interval-2"],
)
def test_fused_losses_and_weights_match_sb3(kw, one_thread):
    """From the same weights, batches and noise, the fused update gives SB3's losses at every step and SB3's
    weights (all networks, targets and the entropy coefficient) after 12 steps, within fp32 rounding."""
    ref, fused = _model(SB3SAC, **kw), _model(SAC, **kw)
    assert fused_unsupported_reason(fused) is None
    w0 = _weights(ref)
    for key, value in _weights(fused).items():
        assert th.equal(value, w0[key]), key
    for k in range(6):
        losses_ref, losses_fused = _train(ref, k, gradient_steps=2), _train(fused, k, gradient_steps=2)
        assert losses_ref.keys() == losses_fused.keys()
        assert len(losses_ref) == (3 if kw.get("ent_coef") == 0.2 else 4)  # no ent_coef_loss for a fixed one
        for key, value in losses_ref.items():
            assert losses_fused[key] == pytest.approx(value, rel=1e-5, abs=1e-6), (k, key)
    assert fused._n_updates == ref._n_updates == 12
    w_ref, w_fused = _weights(ref), _weights(fused)
    for key, value in w_ref.items():
        assert not th.equal(value, w0[key]) or (key.startswith("critic_target") and kw.get("tau") is None), key
        th.testing.assert_close(w_fused[key], value, rtol=1e-4, atol=2e-5, msg=key)
    # the optimizer moments too (the fused step keeps them in the optimizers' own state)
    for ref_opt, fused_opt in ((ref.actor.optimizer, fused.actor.optimizer), (ref.critic.optimizer, fused.critic.optimizer)):
        for p_ref, p_fused in zip(ref_opt.param_groups[0]["params"], fused_opt.param_groups[0]["params"], strict=True):
            s_ref, s_fused = ref_opt.state[p_ref], fused_opt.state[p_fused]
            assert float(s_ref["step"]) == float(s_fused["step"]) == 12
            th.testing.assert_close(s_fused["exp_avg"], s_ref["exp_avg"], rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("route", ["mkl_mm", "openblas", "onednn", "per_product"])
def test_fused_update_on_each_gemm_route_matches_sb3_and_mkl(route, one_thread, monkeypatch, tmp_path):
    """With its products on another library (sb3_pref/gemm.py), the fused update still gives SB3's losses and
    weights after 8 steps, and the weights of the ``mkl`` route, within fp32 rounding."""
    monkeypatch.setenv("SB3_PREF_GEMM_CACHE", str(tmp_path / "gemm_cache.json"))  # per_product times into it
    monkeypatch.setenv("SB3_PREF_GEMM", "openblas")  # the attribute wins over the variable
    kw = {"policy_kwargs": {"net_arch": {"pi": [24, 16], "qf": [16, 8]}, "n_critics": 2}}
    ref, on_mkl, fused = _model(SB3SAC, **kw), _model(SAC, **kw), _model(SAC, **kw)
    on_mkl.gemm, fused.gemm = "mkl", route
    for k in range(4):
        losses_ref, losses_mkl, losses = (_train(m, k, gradient_steps=2) for m in (ref, on_mkl, fused))
        for key, value in losses_ref.items():
            assert losses[key] == pytest.approx(value, rel=1e-5, abs=1e-6), (k, key)
            assert losses[key] == pytest.approx(losses_mkl[key], rel=1e-5, abs=1e-6), (k, key)
    assert fused._fused[1].gemm == route and on_mkl._fused[1].gemm == "mkl"
    w_ref, w_mkl, w = _weights(ref), _weights(on_mkl), _weights(fused)
    for key, value in w_ref.items():
        th.testing.assert_close(w[key], value, rtol=1e-4, atol=2e-5, msg=key)
        th.testing.assert_close(w[key], w_mkl[key], rtol=1e-4, atol=2e-5, msg=key)


def test_gemm_route_survives_save_and_load(tmp_path, one_thread):
    model = _model(SAC)
    model.gemm = "mkl_mm"
    _train(model, 0)
    model.save(tmp_path / "m.zip")
    loaded = SAC.load(tmp_path / "m.zip", device="cpu")
    loaded.set_logger(configure(None, [""]))
    loaded.replay_buffer = model.replay_buffer
    assert loaded.gemm == "mkl_mm"
    _train(loaded, 1)
    assert loaded._fused[1].gemm == "mkl_mm"


def test_mkl_route_keeps_the_plain_torch_calls(one_thread):
    """On ``mkl`` a bound product is the plain ``torch.mm`` / ``torch.bmm`` call on the same buffers, so the update's
    bytes are those from before routes (a 2-D product is not turned into a batch of one)."""
    model = _model(SAC)
    model.gemm = "mkl"
    _train(model, 0)
    update = model._fused[1]
    assert update.gemm == "mkl"
    head = update._heads_grad
    assert head.func is th.mm and head.args[0] is update.d_heads and head.keywords["out"] is update.g_heads
    critic = update._q_out_grad
    assert critic.func is th.bmm and critic.keywords["out"] is update.g_q[-1]


def test_fused_update_detects_a_wrong_gradient(one_thread, monkeypatch):
    """The comparison above can fail: a fused update whose squash correction is off by 1e-3 in epsilon gives
    different weights."""
    ref, fused = _model(SB3SAC), _model(SAC)
    _train(ref, 0), _train(fused, 0)  # builds the fused update
    fused._fused[1].epsilon = 1e-3
    for k in range(1, 4):
        _train(ref, k), _train(fused, k)
    diffs = [(_weights(fused)[key] - v).abs().max().item() for key, v in _weights(ref).items() if key.startswith("actor")]
    assert max(diffs) > 1e-4


def test_save_load_round_trip(tmp_path, one_thread):
    """A saved fused model loads (as the fused class, and as SB3's SAC) with the same weights and optimizer
    state, and the loaded fused model's next steps are the original's, bit for bit."""
    model = _model(SAC)
    for k in range(3):
        _train(model, k)
    model.save(tmp_path / "m.zip")
    loaded = SAC.load(tmp_path / "m.zip", device="cpu")
    loaded.set_logger(configure(None, [""]))
    loaded.replay_buffer = model.replay_buffer
    assert type(loaded) is SAC and loaded._fused is None
    as_sb3 = SB3SAC.load(tmp_path / "m.zip", device="cpu")
    for key, value in _weights(model).items():
        assert th.equal(_weights(loaded)[key], value), key
        assert th.equal(_weights(as_sb3)[key], value), key
    opt, opt_loaded = model.critic.optimizer, loaded.critic.optimizer
    for p, p_loaded in zip(opt.param_groups[0]["params"], opt_loaded.param_groups[0]["params"], strict=True):
        assert th.equal(opt.state[p]["exp_avg_sq"], opt_loaded.state[p_loaded]["exp_avg_sq"])
    for k in range(3, 6):
        assert _train(loaded, k) == _train(model, k)
    for key, value in _weights(model).items():
        assert th.equal(_weights(loaded)[key], value), key


def test_loading_an_sb3_model_continues_as_sb3_would(tmp_path, one_thread):
    """An SB3-trained zip (contiguous parameters and moments) loaded into the fused class continues as SB3
    continues: its optimizer state is taken over, not restarted."""
    ref = _model(SB3SAC)
    for k in range(3):
        _train(ref, k)
    ref.save(tmp_path / "sb3.zip")
    fused = SAC.load(tmp_path / "sb3.zip", device="cpu")
    fused.set_logger(configure(None, [""]))
    fused.replay_buffer = ref.replay_buffer
    for k in range(3, 6):
        losses_ref, losses_fused = _train(ref, k), _train(fused, k)
        for key, value in losses_ref.items():
            assert losses_fused[key] == pytest.approx(value, rel=1e-5, abs=1e-6), (k, key)
    for key, value in _weights(ref).items():
        th.testing.assert_close(_weights(fused)[key], value, rtol=1e-4, atol=2e-5, msg=key)


def test_same_seed_same_weights_and_buffer(one_thread):
    """learn() on a real env: the same seed gives the same weights and replay-buffer bytes; another seed not."""

    def run(seed: int):
        model = SAC("MlpPolicy", "Pendulum-v1", seed=seed, device="cpu", learning_starts=50, batch_size=32,
                    buffer_size=400, policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
        model.learn(150)
        rb = model.replay_buffer
        return _weights(model), b"".join(a.tobytes() for a in (rb.observations, rb.actions, rb.rewards, rb.dones))

    (w_a, buf_a), (w_b, buf_b), (w_c, buf_c) = run(0), run(0), run(1)
    assert buf_a == buf_b and buf_a != buf_c
    for key, value in w_a.items():
        assert th.equal(w_b[key], value), key
    assert not th.equal(w_c["actor.mu.weight"], w_a["actor.mu.weight"])


def test_flat_set_training_mode_sets_sb3s_flags_and_changes_no_byte(one_thread):
    """sb3_pref's MlpPolicy sets the same training flags as SB3's SACPolicy.set_training_mode, module by module,
    and learn() gives the same weights and buffer as with SB3's policy class."""
    from stable_baselines3.sac.policies import SACPolicy

    from sb3_pref.algos.sac import MlpPolicy

    ours, sb3 = _model(SAC), _model(SAC)
    sb3.policy.__class__ = SACPolicy  # the same weights, SB3's recursion
    assert isinstance(ours.policy, MlpPolicy) and type(sb3.policy) is SACPolicy
    for mode in (False, True, False):
        ours.policy.set_training_mode(mode)
        sb3.policy.set_training_mode(mode)
        flags = [(name, m.training) for name, m in ours.policy.named_modules()]
        assert flags == [(name, m.training) for name, m in sb3.policy.named_modules()]
        assert ours.policy.actor.latent_pi[0].training is mode and ours.policy.critic_target.training is False

    def run(policy):
        model = SAC(policy, "Pendulum-v1", seed=0, device="cpu", learning_starts=50, batch_size=32,
                    buffer_size=400, policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
        model.learn(150)
        rb = model.replay_buffer
        return _weights(model), b"".join(a.tobytes() for a in (rb.observations, rb.actions, rb.rewards, rb.dones))

    (w_ours, buf_ours), (w_sb3, buf_sb3) = run("MlpPolicy"), run(SACPolicy)
    assert buf_ours == buf_sb3
    for key, value in w_sb3.items():
        assert th.equal(w_ours[key], value), key


def test_unsupported_models_train_with_sb3s_update(one_thread):
    """gSDE (and any model fused_unsupported_reason names) falls back to SB3's own train(), which still learns."""
    model = _model(SAC, use_sde=True)
    assert fused_unsupported_reason(model) == "gSDE (use_sde=True)"
    before = _weights(model)
    _train(model, 0)
    key = "actor.latent_pi.0.weight"
    assert model._fused is None and not th.equal(_weights(model)[key], before[key])
    model = _model(SAC, policy_kwargs={"net_arch": [16], "activation_fn": th.nn.Tanh})
    assert fused_unsupported_reason(model) == "actor net_arch (non-empty Linear/ReLU layers are fused)"


def test_fused_update_false_is_sb3s_train(one_thread):
    """``fused_update = False`` runs SB3's train(): bit for bit SB3's weights."""
    ref, model = _model(SB3SAC), _model(SAC)
    model.fused_update = False
    for k in range(3):
        assert _train(model, k) == _train(ref, k)
    for key, value in _weights(ref).items():
        assert th.equal(_weights(model)[key], value), key


# ---------------------------------------------------------------------- collect_dataset's SAC path
@pytest.fixture
def data_root(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("SB3_PREF_DATA", str(root))
    return root


def test_collect_uses_the_fused_update_by_default(data_root, one_thread, monkeypatch):
    """collect_dataset(source="sac") trains sb3_pref.algos.sac.SAC (params say so, its own cache name, the same
    bytes for the same seed); sac_update="sb3" is SB3's SAC with the cache name of before; a bad value fails
    cleanly."""
    from sb3_pref.data.collect import collect_dataset
    from sb3_pref.utils import DataError

    used = []
    real_train = SAC.train
    monkeypatch.setattr(SAC, "train", lambda self, *a, **k: (used.append(self._fused_reason), real_train(self, *a, **k))[1])
    kw = dict(source="sac", n_steps=120, progress=False, verbose=False,
              sac_kwargs={"learning_starts": 60, "batch_size": 16, "policy_kwargs": {"net_arch": [16, 16]}})  # fmt: skip
    fused = collect_dataset("Pendulum-v1", seed=0, **kw)
    assert used and set(used) == {None} and fused.metadata["params"]["sac_update"] == "fused"
    again = collect_dataset("Pendulum-v1", seed=0, out=data_root / "again.npz", **kw)
    np.testing.assert_array_equal(again.observations, fused.observations)
    np.testing.assert_array_equal(again.actions, fused.actions)
    n_used = len(used)
    sb3 = collect_dataset("Pendulum-v1", seed=0, sac_update="sb3", **kw)
    assert len(used) == n_used and "sac_update" not in sb3.metadata["params"]
    names = sorted(p.name for p in (data_root / "datasets" / "Pendulum-v1").glob("sac-n120-s0-*.npz"))
    assert len(names) == 2  # the fused and the SB3 runs are cached apart
    with pytest.raises(DataError, match=r"unknown SAC update 'fast'; expected one of \('fused', 'sb3'\)"):
        collect_dataset("Pendulum-v1", seed=0, sac_update="fast", **kw)


def test_cli_sac_update_only_with_source_sac(data_root, capsys):
    from sb3_pref.commands.main import main

    assert main(["collect", "--env", "Pendulum-v1", "--source", "policy", "--episodes", "1", "--sac-update", "sb3"]) == 2
    err = capsys.readouterr().err
    assert "--sac-update only apply to --source sac, not --source policy" in err and "Traceback" not in err
    assert not (data_root / "datasets").exists()


def test_parity_summary_pairs_the_seeds_of_both_updates():
    """benchmarks/analysis/sac_fused_parity.py --summary: mean ± sample std over the seeds, the paired difference,
    the first step at 0.5; a seed without rows of both updates is left out."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "analysis" / "sac_fused_parity.py"
    spec = importlib.util.spec_from_file_location("sac_fused_parity_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rows = []
    for update, seed, by_step in [("sb3", 0, (0.0, 0.5)), ("fused", 0, (0.2, 0.6)), ("sb3", 1, (0.2, 0.3)),
                                  ("fused", 1, (0.0, 0.5)), ("sb3", 2, (0.1, 0.1))]:  # fmt: skip
        for step, value in zip((10_000, 20_000), by_step, strict=True):
            rows.append({"update": update, "seed": str(seed), "step": str(step), "episodes": "1",
                         "success_last_window": str(value), "success_all": str(value / 2), "window": "10", "wall_s": ""})
    text = script.summary(rows, 10_000)
    lines = text.splitlines()
    assert lines[0].startswith("Seeds 0, 1 (mean ± sample std over seeds, ddof = 1)")
    assert lines[4] == "| 10,000 | 0.10 ± 0.14 | 0.10 ± 0.14 | 0.00 ± 0.28 | 0.05 ± 0.07 | 0.05 ± 0.07 | 0.00 ± 0.14 |"
    assert lines[5].startswith("| 20,000 | 0.40 ± 0.14 | 0.55 ± 0.07 | 0.15 ± 0.07 |")
    assert lines[-2:] == ["| 0 | 20,000 | 20,000 |", "| 1 | not by 20,000 | 20,000 |"]
    assert script.summary(rows[-2:], 10_000) == "No seed has rows of both updates yet."
