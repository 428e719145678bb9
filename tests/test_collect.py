"""collect_dataset and ``sb3-pref collect``: scripted, sac and policy sources, cache, card, atomic writes, seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th

from sb3_pref.commands.main import main
from sb3_pref.data.collect import ScriptedMixture, card_path, collect_dataset, rollout
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs import make_env
from sb3_pref.utils import DataError

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "successes", "episode_starts")


@pytest.fixture(autouse=True)
def data_root(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("SB3_PREF_DATA", str(root))
    return root


def assert_same(a: OfflineDataset, b: OfflineDataset) -> None:
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


def assert_consistent_episodes(ds: OfflineDataset) -> None:
    """next_observations[t] == observations[t + 1] inside every episode; an episode ends at a terminal or timeout."""
    ends = ds.episode_starts[1:] - 1
    ended = ds.terminals | ds.timeouts
    assert ended[ends].all()
    inner = np.setdiff1d(np.arange(len(ds) - 1), ends)
    assert not ended[inner].any()
    np.testing.assert_array_equal(ds.next_observations[inner], ds.observations[inner + 1])


def test_scripted_dataset_card_and_cache(data_root, capsys):
    ds = collect_dataset("box-close", n_episodes=4, seed=0, progress=False)
    path = data_root / "datasets" / "box-close" / "scripted-e4-s0.npz"
    assert path.exists()
    assert ds.n_episodes == 4 and len(ds) == 2000 and (ds.episode_lengths == 500).all()
    assert ds.observations.dtype == np.float32 and ds.observations.shape == (2000, 39)
    assert not ds.terminals.any(), "MetaWorld never terminates"
    assert ds.timeouts.sum() == 4 and ds.timeouts[ds.episode_starts[1:] - 1].all()
    assert_consistent_episodes(ds)
    assert ds.metadata["suite"] == "metaworld" and ds.metadata["source"] == "scripted" and ds.metadata["env"] == "box-close"
    assert len(ds.metadata["params"]["quality"]) == 4

    card = json.loads(card_path(path).read_text())
    assert path.with_name("scripted-e4-s0.card.json") == card_path(path)
    assert card["episodes"] == 4 and card["transitions"] == 2000
    assert card["return"]["min"] == pytest.approx(ds.episode_returns.min(), rel=1e-6)
    assert card["return"]["median"] == pytest.approx(float(np.median(ds.episode_returns)), rel=1e-6)
    assert card["success_fraction"] == pytest.approx(ds.episode_successes.mean())
    assert card["source"] == "scripted" and card["seed"] == 0 and card["params"]["mixture"]["chunk"] == 25
    out = capsys.readouterr().out
    assert f"Saved dataset {path}" in out and "4 episodes, 2000 transitions" in out

    mtime = path.stat().st_mtime_ns
    again = collect_dataset("box-close", n_episodes=4, seed=0, progress=False)
    assert f"Loaded cached dataset {path}" in capsys.readouterr().out
    assert path.stat().st_mtime_ns == mtime
    assert_same(ds, again)
    assert not list(path.parent.glob("*.tmp*")), "no temporary files may remain"


def test_scripted_same_seed_same_arrays(tmp_path):
    kw = {"n_episodes": 3, "progress": False, "verbose": False, "env_kwargs": {"max_episode_steps": 150}}
    a = collect_dataset("sweep-into", seed=3, out=tmp_path / "a.npz", **kw)
    b = collect_dataset("sweep-into", seed=3, out=tmp_path / "b.npz", **kw)
    c = collect_dataset("sweep-into", seed=4, out=tmp_path / "c.npz", **kw)
    assert_same(a, b)
    assert_same(a, OfflineDataset.load(tmp_path / "a.npz"))
    assert not np.array_equal(a.observations, c.observations)


def test_scripted_quality_spreads_returns():
    """Quality 1 (the expert with small noise) succeeds and earns far more than quality 0 (mostly novice)."""
    env = make_env("drawer-open", seed=0)
    mix = ScriptedMixture("drawer-open", np.random.default_rng(0))
    low = rollout(env, mix, n_episodes=2, begin_episode=lambda i: mix.begin_episode(0.0))
    high = rollout(env, mix, n_episodes=2, begin_episode=lambda i: mix.begin_episode(1.0))
    low_ret = [ep["rewards"].sum() for ep in low]
    high_ret = [ep["rewards"].sum() for ep in high]
    assert all(ep["successes"].any() for ep in high)
    assert min(high_ret) > 2 * max(low_ret)


def test_cli_out_and_force(tmp_path, capsys):
    out = tmp_path / "mine.npz"
    args = [
        "collect",
        "--env",
        "box-close",
        "--episodes",
        "2",
        "--seed",
        "1",
        "--out",
        str(out),
        "--no-progress",
        "--max-episode-steps",
        "100",
    ]
    assert main(args) == 0
    first = OfflineDataset.load(out)
    assert first.n_episodes == 2 and len(first) == 200
    assert card_path(out).exists()
    capsys.readouterr()
    assert main(args) == 2
    assert f"{out} already exists; pass force=True (--force on the command line) to overwrite it" in capsys.readouterr().err
    out.write_bytes(b"user data")
    assert main([*args[:3], "--episodes", "3", *args[5:]]) == 2
    assert out.read_bytes() == b"user data", "an existing --out must not be overwritten without --force"
    assert main([*args[:3], "--episodes", "3", *args[5:], "--force"]) == 0
    assert OfflineDataset.load(out).n_episodes == 3


def test_interrupted_save_leaves_no_file(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise KeyboardInterrupt("simulated interruption mid-save")

    monkeypatch.setattr(np.lib.format, "write_array", boom)  # mid-way through the .npz
    out = tmp_path / "x.npz"
    with pytest.raises(KeyboardInterrupt, match="simulated interruption"):
        collect_dataset("Pendulum-v1", source="policy", policy="random", n_episodes=1, out=out, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_sac_replay_buffer(data_root, tmp_path, one_thread):
    sac = {"learning_starts": 230, "batch_size": 32}
    ds = collect_dataset("Pendulum-v1", n_steps=260, seed=0, progress=False, sac_kwargs=sac)
    assert ds.metadata["source"] == "sac" and ds.metadata["suite"] == "gym"
    assert ds.metadata["params"]["sac"]["learning_starts"] == 230
    assert len(list((data_root / "datasets" / "Pendulum-v1").glob("sac-n260-s0-*.npz"))) == 1
    # Pendulum episodes are 200 steps; the run stops 60 steps into the second, kept as a timeout.
    assert len(ds) == 260 and ds.episode_lengths.tolist() == [200, 60]
    assert not ds.terminals.any() and ds.timeouts[[199, 259]].all() and ds.timeouts.sum() == 2
    assert_consistent_episodes(ds)
    assert np.abs(ds.actions).max() <= 2.0 and ds.actions.shape == (260, 1)
    # Pendulum's reward is -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2): recompute it from the stored arrays.
    cos, sin, thdot = ds.observations.T
    theta = np.arctan2(sin, cos)
    expected = -(theta**2 + 0.1 * thdot**2 + 0.001 * ds.actions[:, 0] ** 2)
    np.testing.assert_allclose(ds.rewards, expected, rtol=1e-4, atol=1e-4)
    again = collect_dataset("Pendulum-v1", n_steps=260, seed=0, progress=False, sac_kwargs=sac, out=tmp_path / "s.npz")
    assert_same(ds, again)


def test_sac_buffer_is_the_seeds_whatever_the_callers_thread_count(data_root, tmp_path, one_thread):
    """SAC's buffer depends on torch's thread count (matmul sums split by thread: on walker-walk 2 threads act
    differently from the 4th update on), so collection pins it (1 by default) and restores the caller's count: the
    same seed gives the same arrays under a caller's 1 or 2 threads."""
    import torch

    # SB3's own update: its 10 updates here act differently under 2 threads (the fused one's happen not to)
    kw = dict(n_steps=410, seed=0, progress=False, verbose=False, sac_kwargs={"learning_starts": 400},
              env_kwargs={"max_episode_steps": 250}, sac_update="sb3")  # fmt: skip
    two = collect_dataset("walker-walk", torch_threads=2, out=tmp_path / "two.npz", **kw)
    assert torch.get_num_threads() == 1  # the fixture's count, restored
    torch.set_num_threads(2)
    default = collect_dataset("walker-walk", out=tmp_path / "default.npz", **kw)  # under a caller's 2 threads
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)
    one = collect_dataset("walker-walk", out=tmp_path / "one.npz", **kw)
    assert_same(default, one)
    assert default.metadata["params"]["torch_threads"] == 1 and two.metadata["params"]["torch_threads"] == 2
    np.testing.assert_array_equal(two.actions[:401], one.actions[:401])  # random steps, then the first update
    assert not np.array_equal(two.actions, one.actions)  # what the pinning is for
    torch.set_num_threads(2)
    callers = collect_dataset("walker-walk", torch_threads=None, out=tmp_path / "callers.npz", **kw)
    torch.set_num_threads(1)
    assert_same(callers, two)  # None: the caller's 2 threads
    assert callers.metadata["params"]["torch_threads"] == 2
    with pytest.raises(DataError, match=r"^field 'torch_threads': must be a positive integer, got 0$"):
        collect_dataset("walker-walk", torch_threads=0, out=tmp_path / "zero.npz", **kw)
    assert not (tmp_path / "zero.npz").exists()


def _last_window_success(ds, end: int, window: int) -> float:
    """Success fraction of the ``window`` episodes before episode ``end``."""
    hits = [ds.successes[a:b].any() for a, b in zip(ds.episode_starts[:-1], ds.episode_starts[1:], strict=True)]
    return float(np.mean(hits[end - window : end]))


def test_sac_until_success_stops_at_the_first_window_that_reaches_the_target(data_root, tmp_path, one_thread):
    """LiRE's data: SAC's replay buffer up to a success rate. SAC acts at random here (learning never starts), so
    the stop depends on the episodes alone."""
    sac = {"learning_starts": 10_000}
    ds = collect_dataset("point-reach", source="sac", n_steps=3000, seed=0, progress=False, verbose=False,
                         until_success=0.2, success_window=5, sac_kwargs=sac)  # fmt: skip
    info = ds.metadata["params"]["until_success"]
    assert info["reached"] and info["stopped_at_step"] == len(ds) < 3000
    assert_consistent_episodes(ds)
    n = ds.n_episodes
    assert _last_window_success(ds, n, 5) >= 0.2  # the window that stopped it
    assert all(_last_window_success(ds, end, 5) < 0.2 for end in range(5, n))  # no earlier window reached it
    # Not reached: the cap (--steps) ends the run, and the card says so
    capped = collect_dataset("point-reach", source="sac", n_steps=600, seed=0, progress=False, verbose=False,
                             until_success=0.9, success_window=5, sac_kwargs=sac)  # fmt: skip
    assert len(capped) == 600 and capped.metadata["params"]["until_success"]["reached"] is False


def test_sac_keep_last_keeps_the_newest_whole_episodes(data_root, tmp_path, one_thread):
    sac = {"learning_starts": 10_000}
    full = collect_dataset("point-reach", source="sac", n_steps=1500, seed=0, progress=False, verbose=False,
                           sac_kwargs=sac, out=tmp_path / "full.npz")  # fmt: skip
    kept = collect_dataset("point-reach", source="sac", n_steps=1500, seed=0, progress=False, verbose=False,
                           sac_kwargs=sac, keep_last=400, out=tmp_path / "kept.npz")  # fmt: skip
    assert 0 < len(kept) <= 400 and kept.metadata["params"]["keep_last"] == 400
    tail = full.episode_starts[-(kept.n_episodes + 1)]  # the same run's last episodes, array for array
    np.testing.assert_array_equal(kept.observations, full.observations[tail:])
    np.testing.assert_array_equal(kept.rewards, full.rewards[tail:])
    assert len(full) - tail + full.episode_lengths[-(kept.n_episodes + 1)] > 400  # one more episode would not fit


def test_sac_runs_concatenate_cached_runs_in_seed_order(data_root, tmp_path, one_thread, monkeypatch):
    """LiRE's files hold 3 SAC runs: --runs N is the runs of seeds seed..seed+N-1 one after another, each cached on
    its own, so a collection killed in its second run collects only that run again."""
    import sb3_pref.data.collect as collect

    sac = {"learning_starts": 10_000}
    kw = dict(source="sac", n_steps=300, progress=False, verbose=False, sac_kwargs=sac)
    run1 = collect_dataset("point-reach", seed=1, **kw)  # as if a --runs 2 collection had been killed in run 2
    seeds = []
    real = collect._collect_sac
    monkeypatch.setattr(collect, "_collect_sac",
                        lambda env, steps, seed, *a: (seeds.append(seed), real(env, steps, seed, *a))[1])  # fmt: skip
    both = collect_dataset("point-reach", seed=0, runs=2, out=tmp_path / "both.npz", **kw)
    assert seeds == [0]  # seed 1 came from the cache
    run0 = collect_dataset("point-reach", seed=0, **kw)
    assert seeds == [0]
    assert both.n_episodes == run0.n_episodes + run1.n_episodes and len(both) == 600
    for k in FIELDS[:-1]:
        np.testing.assert_array_equal(getattr(both, k), np.concatenate([getattr(run0, k), getattr(run1, k)]), err_msg=k)
    np.testing.assert_array_equal(both.episode_starts[run0.n_episodes :], run1.episode_starts + len(run0))
    assert both.metadata["run_seeds"] == [0, 1] and len(both.metadata["params"]["runs"]) == 2
    assert_consistent_episodes(both)
    (tmp_path / "again").mkdir()
    collect_dataset("point-reach", seed=0, runs=2, out=tmp_path / "again" / "both.npz", **kw)
    assert (tmp_path / "again" / "both.npz").read_bytes() == (tmp_path / "both.npz").read_bytes() and seeds == [0]


def test_concatenate_refuses_datasets_of_different_widths():
    a = OfflineDataset.from_episodes([{k: np.zeros((3, 2)) for k in ("observations", "next_observations", "actions")}
                                      | {"rewards": np.zeros(3), "timeouts": np.array([0, 0, 1])}])  # fmt: skip
    b = OfflineDataset.from_episodes([{k: np.zeros((3, 2)) for k in ("observations", "next_observations")}
                                      | {"actions": np.zeros((3, 1)), "rewards": np.zeros(3)}])  # fmt: skip
    with pytest.raises(DataError, match="field 'act_dim': dataset 1 has act_dim 1, dataset 0 has 2"):
        OfflineDataset.concatenate([a, b])
    with pytest.raises(DataError, match="no datasets given"):
        OfflineDataset.concatenate([])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--until-success", "1.5"], "field 'until_success': must be a success fraction in (0, 1], got 1.5"),
        (["--until-success", "0.5", "--source", "scripted"],
         "field 'source': --until-success only apply to --source sac, not --source scripted"),
        (["--keep-last", "0"], "field 'keep_last': must be a positive integer, got 0"),
        (["--success-window", "4"], "field 'success_window': --success-window needs --until-success"),
        (["--runs", "0"], "field 'runs': must be a positive integer, got 0"),
        (["--runs", "2", "--source", "scripted"], "field 'source': --runs only apply to --source sac, not --source scripted"),
        (["--sac-params", "batch_size"], "--sac-params 'batch_size' must look like key:value (e.g. batch_size:512)"),
        (["--sac-params", "bogus:1"], "field 'sac_kwargs': SAC has no parameter 'bogus'; it takes action_noise, batch_size"),
        (["--sac-params", "seed:1"], "field 'sac_kwargs': 'seed' is set by the collection itself, not by sac_kwargs"),
        (["--sac-params", "batch_size:8", "--source", "scripted"],
         "field 'source': --sac-params only apply to --source sac, not --source scripted"),
    ],
)  # fmt: skip
def test_sac_stop_options_bad_input(data_root, capsys, argv, message):
    from sb3_pref.commands.main import main

    source = [] if "--source" in argv else ["--source", "sac"]
    assert main(["collect", "--env", "point-reach", "--steps", "50", *source, *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (data_root / "datasets").exists() or not list((data_root / "datasets").rglob("*.npz"))


def test_sac_params_reach_sac_and_the_card(data_root, tmp_path, one_thread):
    """--sac-params key:value: SAC is built with them (a smaller net: fewer weights, other bytes) and the card says so."""
    import json

    from sb3_pref.commands.main import main
    from sb3_pref.data.collect.cache import card_path

    base = ["collect", "--env", "Pendulum-v1", "--source", "sac", "--steps", "220", "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "a.npz"), "--sac-params", "learning_starts:200", "batch_size:16"]) == 0
    assert main([*base, "--out", str(tmp_path / "b.npz"), "--sac-params", "learning_starts:200", "batch_size:16",
                 "policy_kwargs:{net_arch: [8]}"]) == 0  # fmt: skip
    a, b = (json.loads(card_path(tmp_path / f"{n}.npz").read_text())["params"]["sac"] for n in "ab")
    assert a["batch_size"] == 16 and a["learning_starts"] == 200 and "policy_kwargs" not in a
    assert b["policy_kwargs"].startswith("{'net_arch': [8]")
    first = OfflineDataset.load(tmp_path / "a.npz")
    second = OfflineDataset.load(tmp_path / "b.npz")
    assert np.array_equal(first.observations[:200], second.observations[:200])  # the same random warm-up
    assert not np.array_equal(first.actions[200:], second.actions[200:])  # then two different policies


def _lines(stream) -> list[str]:
    """The progress lines a tqdm bar wrote to a non-terminal stream (each redraw starts with a carriage return)."""
    return [line.strip() for line in stream.getvalue().replace("\n", "\r").split("\r") if line.strip()]


def test_progress_prints_lines_when_stderr_is_not_a_terminal(tmp_path, monkeypatch, one_thread):
    """SAC and policy collection: not on a terminal, the bar is a line per interval (patched small here) plus a last
    one with the totals; the collected arrays do not depend on the bar."""
    import io

    from sb3_pref.data import collect

    sac = {"learning_starts": 230, "batch_size": 32}
    quiet = collect_dataset("Pendulum-v1", n_steps=260, seed=0, progress=False, verbose=False, sac_kwargs=sac,
                            out=tmp_path / "quiet.npz")  # fmt: skip
    policy_quiet = collect_dataset("Pendulum-v1", source="policy", policy="random", n_episodes=3, seed=0, progress=False,
                                   verbose=False, out=tmp_path / "pq.npz")  # fmt: skip

    # the default interval: a first line and a last one, nothing between
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    collect_dataset("Pendulum-v1", source="policy", policy="random", n_episodes=3, seed=0, verbose=False,
                    out=tmp_path / "p0.npz")  # fmt: skip
    lines = _lines(stream)
    assert len(lines) == 2 and "3/3" in lines[-1] and "success=0.00" in lines[-1]

    monkeypatch.setattr(collect.rollouts, "PROGRESS_INTERVAL_S", 0.0)
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    shown = collect_dataset("Pendulum-v1", n_steps=260, seed=0, verbose=False, sac_kwargs=sac, out=tmp_path / "shown.npz")
    policy_shown = collect_dataset("Pendulum-v1", source="policy", policy="random", n_episodes=3, seed=0, verbose=False,
                                   out=tmp_path / "ps.npz")  # fmt: skip
    lines = _lines(stream)
    sac_lines = [line for line in lines if line.startswith("sac Pendulum-v1")]
    policy_lines = [line for line in lines if line.startswith("policy Pendulum-v1")]
    assert len(sac_lines) > 10 and "260/260" in sac_lines[-1] and "episodes=1" in sac_lines[-1]
    assert all(any(f" {k}/3 " in line for line in policy_lines) for k in range(4))
    assert "3/3" in policy_lines[-1] and "steps=600" in policy_lines[-1]
    assert_same(quiet, shown)
    assert_same(policy_quiet, policy_shown)


def test_policy_random_and_zip(tmp_path):
    a = collect_dataset("Pendulum-v1", source="policy", policy="random", n_episodes=2, seed=0, progress=False)
    b = collect_dataset(
        "Pendulum-v1", source="policy", policy="random", n_episodes=2, seed=0, progress=False, out=tmp_path / "b.npz"
    )
    assert_same(a, b)
    assert a.n_episodes == 2 and a.metadata["params"]["policy"] == "random"

    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", make_env("Pendulum-v1"), seed=0, device="cpu")
    model.save(tmp_path / "td3.zip")
    ds = collect_dataset(
        "Pendulum-v1", source="policy", policy=tmp_path / "td3.zip", n_episodes=1, seed=0, deterministic=True, progress=False
    )
    expected = model.predict(ds.observations, deterministic=True)[0]
    np.testing.assert_allclose(ds.actions, expected, atol=1e-5)


def test_dmc_metadata_records_key_order():
    ds = collect_dataset(
        "walker-walk",
        source="policy",
        n_episodes=2,
        seed=0,
        progress=False,
        env_kwargs={"max_episode_steps": 30, "obs_order": "alphabetical"},
    )
    assert ds.metadata["suite"] == "dmc" and ds.metadata["obs_order"] == "alphabetical"
    assert ds.metadata["obs_keys"] == [["height", 1], ["orientations", 14], ["velocity", 9]]
    assert ds.observations.shape == (60, 24) and ds.episode_lengths.tolist() == [30, 30]


def test_scripted_point_reach(tmp_path):
    """point-reach has a scripted source too (the zoo's default dataset for it): seeded, consistent, mixed quality."""
    from sb3_pref.envs.point import PointReachExpert

    kw = {"n_episodes": 40, "progress": False, "verbose": False, "env_kwargs": {"terminate_on_success": False}}
    a = collect_dataset("point-reach", source="scripted", seed=1, out=tmp_path / "a.npz", **kw)
    assert_same(a, collect_dataset("point-reach", source="scripted", seed=1, out=tmp_path / "b.npz", **kw))
    c = collect_dataset("point-reach", source="scripted", seed=2, out=tmp_path / "c.npz", **kw)
    assert not np.array_equal(a.actions, c.actions)
    assert_consistent_episodes(a)
    assert a.n_episodes == 40 and len(a) == 40 * 50 and a.actions.shape == (len(a), 2)
    assert a.metadata["source"] == "scripted" and a.metadata["env_kwargs"] == {"terminate_on_success": False}
    assert 0.3 < a.episode_successes.mean() < 1.0
    returns = np.array([a.episode(i)["rewards"].sum() for i in range(a.n_episodes)])
    early, late = returns[:10].mean(), returns[-10:].mean()  # quality rises over the dataset
    assert late > early + 5, (early, late)
    expert = PointReachExpert(step_size=0.1)
    np.testing.assert_allclose(expert.get_action(np.array([0.0, 0.0, 0.05, -1.0])), [0.5, -1.0])


def test_bad_requests_fail_cleanly(tmp_path):
    with pytest.raises(DataError, match="source 'scripted' needs a MetaWorld task or point-reach"):
        collect_dataset("Pendulum-v1", source="scripted", n_episodes=1, progress=False)
    with pytest.raises(DataError, match=r"unknown source 'expert'; expected one of \('scripted', 'sac', 'policy'\)"):
        collect_dataset("box-close", source="expert")
    with pytest.raises(ValueError, match="give n_episodes or n_steps, not both"):
        collect_dataset("box-close", n_episodes=2, n_steps=100)
    with pytest.raises(DataError, match="field 'n_episodes': must be a positive integer, got 0"):
        collect_dataset("box-close", n_episodes=0)
    with pytest.raises(FileNotFoundError, match=r"policy file .*missing\.zip not found"):
        collect_dataset("Pendulum-v1", source="policy", policy=tmp_path / "missing.zip", n_episodes=1, progress=False)
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="cannot load an SB3 model from this file"):
        collect_dataset("Pendulum-v1", source="policy", policy=bad, n_episodes=1, progress=False)


def test_cli_policy_implies_source(tmp_path, capsys):
    out = tmp_path / "rand.npz"
    assert main(["collect", "--env", "Pendulum-v1", "--policy", "random", "--episodes", "1", "--out", str(out)]) == 0
    ds = OfflineDataset.load(out)
    assert ds.metadata["source"] == "policy" and ds.n_episodes == 1 and len(ds) == 200
    capsys.readouterr()
    assert main(["collect", "--env", "Pendulum-v1", "--source", "sac", "--policy", "random"]) == 2
    assert "--policy is only used with --source policy, not --source sac" in capsys.readouterr().err


def _npz_bytes_equal(a, b) -> None:
    assert a.read_bytes() == b.read_bytes()


def test_parallel_scripted_collection_has_the_bytes_of_one_process(tmp_path, one_thread):
    kw = {"n_episodes": 4, "seed": 2, "progress": False, "verbose": False, "env_kwargs": {"max_episode_steps": 60}}
    one = collect_dataset("box-close", out=tmp_path / "one" / "d.npz", n_jobs=1, **kw)
    two = collect_dataset("box-close", out=tmp_path / "two" / "d.npz", n_jobs=2, **kw)
    assert_same(one, two)
    _npz_bytes_equal(tmp_path / "one" / "d.npz", tmp_path / "two" / "d.npz")  # the name is in the metadata
    assert one.n_episodes == 4 and len({tuple(o) for o in one.observations[one.episode_starts[:-1]]}) == 4


def test_parallel_policy_collection_has_the_bytes_of_one_process(tmp_path, one_thread):
    """A random policy (the action space's draws) and a stochastic SB3 policy (torch's draws)."""
    from stable_baselines3 import TD3

    TD3("MlpPolicy", make_env("Pendulum-v1"), seed=0, device="cpu").save(tmp_path / "td3.zip")
    for policy in ("random", tmp_path / "td3.zip"):
        kw = {"source": "policy", "policy": policy, "n_episodes": 3, "seed": 1, "progress": False, "verbose": False,
              "deterministic": False, "env_kwargs": {"max_episode_steps": 40}}  # fmt: skip
        one = collect_dataset("Pendulum-v1", out=tmp_path / "one" / "d.npz", force=True, n_jobs=1, **kw)
        two = collect_dataset("Pendulum-v1", out=tmp_path / "two" / "d.npz", force=True, n_jobs=2, **kw)
        assert_same(one, two)
        _npz_bytes_equal(tmp_path / "one" / "d.npz", tmp_path / "two" / "d.npz")


def test_default_workers_follow_torch_threads_and_the_episode_count(monkeypatch):
    """None: this process's torch threads (at most the cores), -1: every core; one worker per 25,000 steps at most."""
    import sb3_pref.data.collect as collect

    monkeypatch.setattr(collect, "available_cores", lambda: 2)
    threads = th.get_num_threads()
    try:
        th.set_num_threads(2)
        assert [collect._n_jobs(None, n) for n in (10, 99, 100, 300)] == [1, 1, 2, 2]  # 500-step episodes
        assert collect._n_jobs(None, 200, 50) == 1  # point-reach's 200 short episodes: 10k steps, one process
        th.set_num_threads(1)  # a grid job's share: one process
        assert collect._n_jobs(None, 300) == 1 and collect._n_jobs(-1, 300) == 2 and collect._n_jobs(3, 2) == 2
    finally:
        th.set_num_threads(threads)


def test_parallel_collection_falls_back_to_one_process_when_the_blocks_do_not_join(tmp_path, one_thread):
    """CartPole's episodes end early: a worker that skips episodes of the time limit's length starts elsewhere."""
    kw = {"source": "policy", "policy": "random", "n_episodes": 4, "seed": 0, "progress": False, "verbose": False}
    one = collect_dataset("CartPole-v1", out=tmp_path / "one.npz", n_jobs=1, **kw)
    with pytest.warns(UserWarning, match="the workers' episode blocks do not join up"):
        two = collect_dataset("CartPole-v1", out=tmp_path / "two.npz", n_jobs=2, **kw)
    assert_same(one, two)
    message = r"field 'n_jobs': must be a positive integer, -1 \(every core\) or None \(this process's torch threads\), got 0"
    with pytest.raises(DataError, match=message):
        collect_dataset("CartPole-v1", out=tmp_path / "x.npz", n_jobs=0, **kw)
    assert not (tmp_path / "x.npz").exists()


def test_collection_says_how_long_it_will_take(tmp_path, capsys):
    kw = {"source": "policy", "policy": "random", "n_episodes": 3, "seed": 0, "progress": False}
    collect_dataset("Pendulum-v1", out=tmp_path / "a.npz", n_jobs=1, verbose=True, **kw)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[sb3-pref] collect:")]
    assert len(lines) == 1 and lines[0].startswith("[sb3-pref] collect: policy Pendulum-v1, 3 episodes, about ")
    assert lines[0].endswith(" episodes/s over 3 episodes)")
    collect_dataset("Pendulum-v1", out=tmp_path / "b.npz", n_jobs=1, verbose=False, **kw)
    assert "[sb3-pref]" not in capsys.readouterr().out
