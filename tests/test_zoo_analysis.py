"""sb3_pref.zoo.analysis (a run's reward against the ground truth, a grid's cost) and the thin scripts
benchmarks/analysis/reward_correlation.py and grid_cost.py that print it."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sb3_pref.zoo import analysis

ROOT = Path(__file__).resolve().parent.parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmarks_analysis_{name}", ROOT / "benchmarks" / "analysis" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_reward_correlation_scores_each_runs_own_model_on_its_dataset(tmp_path, capsys, one_thread):
    import torch
    import yaml

    from sb3_pref.data import OfflineDataset
    from sb3_pref.data.teacher import ScriptedTeacher
    from sb3_pref.reward.ensemble import RewardEnsemble
    from sb3_pref.reward.relabel import pearson, relabel
    from sb3_pref.utils import DataError

    rng = np.random.default_rng(0)
    eps = []
    for _ in range(24):
        obs = rng.normal(size=(20, 3)).astype(np.float32)
        obs[:, 0] += rng.uniform(-1, 1)
        eps.append({"observations": obs, "actions": rng.normal(size=(20, 2)), "rewards": obs[:, 0] + 1.0,
                    "next_observations": obs, "timeouts": np.r_[np.zeros(19), 1.0],
                    "successes": np.full(20, float(obs[:, 0].mean() > 0))})  # fmt: skip
    ds = OfflineDataset.from_episodes(eps, metadata={"env": "toy-env"})
    path = ds.save(tmp_path / "toy.npz")
    prefs = ScriptedTeacher(segment_length=5).sample(ds, 30, 5, seed=0)
    models = [RewardEnsemble(n_members=2, n_epochs=s + 1, random_state=s).fit(prefs) for s in (0, 1)]
    out = tmp_path / "bench"
    for method, seed, model in [("mr-linear", 0, models[0]), ("mr-linear", 1, models[1]), ("gt", 0, None)]:
        run = out / "runs" / "toy-env" / method / f"seed_{seed}" / "abc" / "0"
        run.mkdir(parents=True)
        (run / "summary.json").write_text("{}")
        config = {"env": "toy-env", "dataset": str(path), "data": {"seed": 0}, "reward": {"model": "mr-linear"}}
        (run / "config.yml").write_text(yaml.safe_dump(config))
        if model is not None:
            model.save(run / "reward_model.pt")
    script = _load("reward_correlation")
    assert script.main(["--out", str(out)]) == 0
    table = pd.read_csv(out / "reward_correlation.csv")
    assert list(zip(table.method, table.seed, strict=True)) == [("mr-linear", 0), ("mr-linear", 1)]  # gt saved no model
    for row, model in zip(table.itertuples(), models, strict=True):
        assert row.pearson == pytest.approx(pearson(ds, model), abs=1e-6)
        figures = ds.return_success_figures(rewards=relabel(ds, model))
        assert row.success_among_top_returns == pytest.approx(figures["success_among_top_returns"])
        assert row.return_success_correlation == pytest.approx(figures["return_success_correlation"], abs=1e-6)
        r = relabel(ds, model).astype(np.float64)
        z = (r - r.mean()) / r.std()
        success = ds.successes.astype(bool)  # whole episodes succeed or fail in this dataset
        assert row.reward_std == pytest.approx(r.std()) and row.reward_p95 == pytest.approx(np.percentile(r, 95))
        assert row.z_success_steps == pytest.approx(z[success].mean()) and row.z_success_steps > 0
        assert row.z_failing_episodes == pytest.approx(z[~success].mean()) and row.z_failing_episodes < 0
        per_episode = [np.corrcoef(r[e * 20 : (e + 1) * 20], ds.rewards[e * 20 : (e + 1) * 20])[0, 1] for e in range(24)]
        assert row.within_episode_pearson == pytest.approx(np.mean(per_episode))
        members = model.predict_members(ds.observations, ds.actions).astype(np.float64)
        assert row.member_std == pytest.approx(members.std(0).mean()) and row.member_std > 0
    assert table.pearson[0] != pytest.approx(table.pearson[1], abs=1e-6)
    constant = OfflineDataset.from_episodes([{**eps[0], "rewards": np.ones(20)}, eps[1]])  # episode 0: GT constant
    r = relabel(constant, models[0])
    assert analysis.within_episode_pearson(constant, r) == pytest.approx(np.corrcoef(r[20:], eps[1]["rewards"])[0, 1])
    assert np.isnan(analysis.within_episode_pearson(constant.subset(np.arange(1)), r[:20]))
    assert np.isnan(analysis.member_std(ds, object()))
    models[0].predict_batch_size = 64  # 480 rows: 8 batches, the last one short
    rewards, spread = analysis.scores(ds, models[0])
    assert rewards.dtype == np.float32 and rewards.tobytes() == relabel(ds, models[0]).tobytes()
    assert spread == analysis.member_std(ds, models[0]) == pytest.approx(table.member_std[0])
    broken = RewardEnsemble.load(out / "runs" / "toy-env" / "mr-linear" / "seed_0" / "abc" / "0" / "reward_model.pt")
    with torch.no_grad():
        next(broken.net_.parameters()).fill_(float("nan"))
    with pytest.raises(DataError, match=r"^field 'rewards': the model returned NaN or inf at row 0$"):
        analysis.scores(ds, broken)
    other = tmp_path / "shape.csv"  # --envs and --results: the same rows, another file
    assert script.main(["--out", str(out), "--envs", "toy-env", "--results", str(other)]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(other), table)
    assert script.main(["--out", str(out / "runs"), "--results", str(other)]) == 0  # cuda_wrong_pairs.py's layout
    pd.testing.assert_frame_equal(pd.read_csv(other), table)
    capsys.readouterr()
    assert script.main(["--out", str(out), "--envs", "sweep"]) == 2
    msg = f"reward_correlation.py: error: no finished run of sweep with a reward_model.pt under {out}\n"
    assert capsys.readouterr().err == msg
    capsys.readouterr()
    assert script.main(["--out", str(tmp_path / "empty")]) == 2
    msg = f"reward_correlation.py: error: no finished run with a reward_model.pt under {tmp_path / 'empty'}\n"
    assert capsys.readouterr().err == msg
    with pytest.raises(ValueError, match=r"^no finished run of sweep with a reward_model.pt under "):
        analysis.reward_correlation(out, envs=["sweep"])
    lines = []
    pd.testing.assert_frame_equal(analysis.reward_correlation(out, log=lines.append), table.assign(run=table.run))
    assert lines[0].startswith("toy-env mr-linear seed 0: Pearson ") and len(lines) == 2
    summary = analysis.summarize_correlation(table)
    assert summary.loc[("toy-env", "mr-linear"), ("pearson", "mean")] == round(table.pearson.mean(), 3)


def test_grid_cost_sums_run_and_stage_times_and_marks_resumed_grids(tmp_path, capsys):
    script = _load("grid_cost")
    runs = [("a", "cuda", 0, 600.0, None, None, {"score": 120.0, "reward": 60.0, "iql": 400.0, "evaluate": 20.0}),
            ("b", "cuda", 0, 1200.0, 30000, {"policy": "bf16"}, {"iql": 1100.0}),
            ("a", "gt", 1, 360.0, None, {"reward": None, "policy": "bf16"}, {"iql": 300.0, "evaluate": 60.0})]
    for env, method, seed, seconds, resumed, precision, timings in runs:
        folder = tmp_path / "g" / "runs" / env / method / f"seed_{seed}"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"total_seconds": seconds, "resumed_at_step": resumed,
                                                         "precision": precision, "timings": timings}))  # fmt: skip
    assert script.main([str(tmp_path / "g")]) == 0
    out = capsys.readouterr().out
    # cuda: 2 runs, one fp32 (no precision recorded), one resumed; median 15 min; 0.5 h; stages summed per column
    assert "| g | cuda | 2 | 1 / 1 | 1 | 15.0 | 0.50 | 0.03 | 0.02 | 0.42 | 0.01 |" in out
    assert "| g | gt | 1 | 0 / 1 | 0 | 6.0 | 0.10 | 0.00 | 0.00 | 0.08 | 0.02 |" in out
    assert "| g | 3 | 1 | >= 0.6 | >= 0.3 |" in out  # a resumed run makes the sums lower bounds
    (tmp_path / "g" / "runs" / "b" / "cuda" / "seed_0" / "summary.json").write_text('{"success_rate": 1.0}')
    assert script.main([str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err
    assert err == (f"grid_cost.py: error: {tmp_path / 'g/runs/b/cuda/seed_0/summary.json'}: not a run summary "
                   "with total_seconds ('total_seconds')\n")  # fmt: skip
    assert script.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err == (f"grid_cost.py: error: {tmp_path}: no runs/<env>/<method>/seed_<s>/summary.json"
                                       " (not a published grid)\n")  # fmt: skip
    (tmp_path / "g" / "runs" / "b" / "cuda" / "seed_0" / "summary.json").write_text(json.dumps({"total_seconds": 7200.0}))
    report = analysis.grid_cost_report(analysis.read_grid_runs(tmp_path / "g"), parallel=4)
    assert report.splitlines()[-3] == "| grid | runs | resumed | run hours | wall hours, 4 at a time |"
    assert report.splitlines()[-1] == "| g | 3 | 0 | 2.3 | 0.6 |"  # 600 + 7200 + 360 s = 2.27 h; over 4 runs at a time
    with pytest.raises(ValueError, match=r"^parallel must be at least 1, got 0$"):
        analysis.grid_cost_report(analysis.read_grid_runs(tmp_path / "g"), parallel=0)


def _grid_csv(path: Path, runs: dict[tuple[str, str], list[float]]) -> Path:
    rows = [{"env": env, "method": method, "seed": s, "success_rate": v, "mean_return": 0.0}
            for (env, method), values in runs.items() for s, v in enumerate(values)]  # fmt: skip
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_data_kind_pairs_each_grids_seeds_and_bootstraps_the_gap_between_grids(tmp_path, capsys):
    script = _load("data_kind")
    envs = ("box-close", "dial-turn", "sweep-into")
    scripted = {}
    lire = {}
    for i, env in enumerate(envs):
        scripted[(env, "gt")] = [1.0, 1.0, 1.0] if env == "dial-turn" else [0.5, 0.6, 0.7]
        scripted[(env, "mr-linear")] = [1.0, 0.96, 1.0] if env == "dial-turn" else [0.3, 0.3, 0.4]
        scripted[(env, "cuda")] = [1.0, 1.0, 0.98] if env == "dial-turn" else [0.3, 0.4, 0.4]
        lire[(env, "gt")] = [0.1, 0.2, 0.1]
        lire[(env, "mr-linear")] = [0.0, 0.1, 0.0]
        lire[(env, "cuda")] = [0.2 + 0.1 * i, 0.3, 0.2]
    lire[("box-close", "confidence")] = [0.9, 0.9, 0.9]  # a method the comparison does not use
    s_csv, l_csv = _grid_csv(tmp_path / "s.csv", scripted), _grid_csv(tmp_path / "l.csv", lire)
    pd.DataFrame({"task": list(envs), "file": "x.npz", "succeeding": [0.2, 0.3, 0.39]}).to_csv(tmp_path / "sd.csv", index=False)
    buffers = pd.DataFrame({"env": ["box-close", "box-close", "dial-turn", "dial-turn"], "seed": 0,
                            "cut": ["q", "success50", "q", "success50"], "success_fraction": [0.2, 0.05, 0.01, 0.0],
                            "success_50_step": [400000, 400000, None, None]})  # fmt: skip
    buffers.to_csv(tmp_path / "lb.csv", index=False)
    shares = script.lire_shares(tmp_path / "lb.csv")
    assert shares == {"box-close": (0.05, "success50"), "dial-turn": (0.01, "q")}  # own cut where reached, q otherwise

    args = ["--scripted", str(s_csv), "--lire", str(l_csv), "--scripted-data", str(tmp_path / "sd.csv"),
            "--lire-data", str(tmp_path / "lb.csv"), "--bootstrap-reps", "200", "--out", str(tmp_path / "dk.md"),
            "--figure", str(tmp_path / "dk.png")]  # fmt: skip
    assert script.main(args) == 0
    grids = {"scripted": script.grid_scores(pd.read_csv(s_csv), None), "lire": script.grid_scores(pd.read_csv(l_csv), None)}
    result = script.compute(grids, {"scripted": {}, "lire": {}}, 200, 0)
    rows = {r["env"]: r for r in result["rows"]}
    assert rows["box-close"]["scripted"]["gain"] == pytest.approx(0.1 / 3)
    assert rows["sweep-into"]["lire"]["gain"] == pytest.approx((0.4 + 0.2 + 0.2) / 3)
    assert rows["dial-turn"]["scripted"]["headroom"] == "ceiling" and rows["box-close"]["scripted"]["headroom"] == ""
    assert rows["box-close"]["paper"] == pytest.approx(0.64 - 0.44)  # Table 2's CUDA - MR-linear
    lire_gain = np.mean([rows[e]["lire"]["gain"] for e in envs])
    scripted_gain = np.mean([rows[e]["scripted"]["gain"] for e in envs])
    gap, (lo, hi) = result["pooled"]["gap"]
    assert gap == pytest.approx(lire_gain - scripted_gain) and lo <= gap <= hi
    assert result["with_headroom"]["envs"] == ["box-close", "sweep-into"]
    assert result == script.compute(grids, {"scripted": {}, "lire": {}}, 200, 0)  # the same bootstrap seed, the same draws
    text = (tmp_path / "dk.md").read_text()
    assert "| box-close | 0.20 / 0.05 | 0.60 / 0.13 |" in text and "(n=3, ceiling)" in text
    assert (tmp_path / "dk.png").stat().st_size > 0

    # a LiRE-style grid still running: a task without CUDA and MR-linear runs of one seed is left out and listed
    partial = {k: v for k, v in lire.items() if k != ("dial-turn", "cuda")}
    p_csv = _grid_csv(tmp_path / "p.csv", partial)
    assert script.main([*args[:2], "--lire", str(p_csv), "--bootstrap-reps", "50", "--out", str(tmp_path / "p.md")]) == 0
    result = script.compute({"scripted": grids["scripted"], "lire": script.grid_scores(pd.read_csv(p_csv), None)},
                            {"scripted": {}, "lire": {}}, 50, 0)  # fmt: skip
    assert result["envs"] == ["box-close", "sweep-into"] and result["pending"] == ["dial-turn"]
    text = (tmp_path / "p.md").read_text()
    assert "Not yet in the LiRE-style grid with runs of both methods for a seed: dial-turn." in text
    assert "## Over the 2 tasks" not in text  # the over-task statistics need 3 tasks
    only_gt = _grid_csv(tmp_path / "g.csv", {k: v for k, v in lire.items() if k[1] == "gt"})
    assert script.main([*args[:2], "--lire", str(only_gt)]) == 2
    assert capsys.readouterr().err.strip() == ("data_kind.py: error: no task of the LiRE-style grid has a seed with "
                                               "runs of both cuda and mr-linear yet")  # fmt: skip

    assert script.main(["--scripted", str(tmp_path / "none.csv"), "--lire", str(l_csv)]) == 2
    assert capsys.readouterr().err.strip() == f"data_kind.py: error: --scripted {tmp_path / 'none.csv'}: no such file"
    pd.DataFrame({"env": ["box-close"], "method": ["gt"], "seed": [0]}).to_csv(tmp_path / "bad.csv", index=False)
    assert script.main(["--scripted", str(s_csv), "--lire", str(tmp_path / "bad.csv")]) == 2
    assert capsys.readouterr().err.strip() == f"data_kind.py: error: --lire {tmp_path / 'bad.csv'}: no column success_rate"


def test_dataset_quality_csv_holds_the_tables_figures_unrounded(tmp_path, capsys):
    from sb3_pref.data import OfflineDataset

    script = _load("dataset_quality")
    rng = np.random.RandomState(0)
    length = 5
    episodes = []
    for reward, ok in ((3.0, True), (1.0, False), (2.0, True), (0.5, False)):
        success = np.zeros(length, dtype=bool)
        success[-1] = ok
        timeouts = np.zeros(length, dtype=bool)
        timeouts[-1] = True
        episodes.append({"observations": rng.randn(length, 3), "actions": rng.randn(length, 2),
                         "rewards": np.full(length, reward), "next_observations": rng.randn(length, 3),
                         "terminals": np.zeros(length, dtype=bool), "timeouts": timeouts, "successes": success})  # fmt: skip
    ds = OfflineDataset.from_episodes(episodes, metadata={"env": "box-close"})
    ds.save(tmp_path / "d.npz")
    assert script.main([str(tmp_path / "d.npz"), "--csv", str(tmp_path / "q.csv")]) == 0
    row = pd.read_csv(tmp_path / "q.csv").iloc[0]
    assert (row["task"], row["episodes"], row["succeeding"]) == ("box-close", 4, 0.5)
    assert row["return_succeeding"] == pytest.approx(length * 2.5) and row["return_failing"] == pytest.approx(length * 0.75)
    assert "| box-close | d.npz | 4 | 0.500 |" in capsys.readouterr().out


def test_label_draws_splits_the_gains_variance_between_pair_sets_and_seeds(tmp_path, capsys):
    script = _load("label_draws")
    gains = {0: [0.1, 0.2, 0.3], 1: [0.3, 0.4, 0.5], 2: [-0.2, -0.1, 0.0]}  # seed spread 0.1 in each, means 0.2/0.4/-0.1
    paths = []
    for k, g in gains.items():
        runs = {("sweep-into", "mr-linear"): [0.2, 0.2, 0.2], ("sweep-into", "cuda"): [0.2 + x for x in g]}
        if k == 0:
            runs[("sweep-into", "gt")] = [0.5, 0.6, 0.7]
        paths.append(f"{k}={_grid_csv(tmp_path / f'p{k}.csv', runs)}")
    args = [a for p in paths for a in ("--pair-set", p)] + ["--envs", "sweep-into", "--out", str(tmp_path / "ld.md")]
    assert script.main(args) == 0
    tables = {k: pd.read_csv(tmp_path / f"p{k}.csv") for k in gains}
    (row,) = script.compute(tables, ["sweep-into"], [0, 1, 2])
    # MS_within = 0.01 (every set's seed variance), MS_between = 3 * var(0.2, 0.4, -0.1) = 3 * 0.19 / 3 = 0.19
    between = 3 * np.var([0.2, 0.4, -0.1], ddof=1)
    assert between == pytest.approx(0.19)
    assert row["split"]["seeds"] == pytest.approx(0.01)
    assert row["split"]["pairs"] == pytest.approx((0.19 - 0.01) / 3)
    assert row["split"]["pairs_share"] == pytest.approx(0.06 / 0.07)
    assert row["same_sign"] is False
    text = (tmp_path / "ld.md").read_text()
    assert "| sweep-into | gt | 0.60 ± 0.10 | 0.60 ± 0.10 | 0.60 ± 0.10 | - | 0.10 |" in text
    assert "| sweep-into | +0.20 [-0.05, +0.45] | +0.40 [+0.15, +0.65] | -0.10 [-0.35, +0.15] | no |" in text

    assert script.main(["--pair-set", "one=x.csv", "--envs", "sweep-into"]) == 2
    assert capsys.readouterr().err.strip() == "label_draws.py: error: --pair-set takes K=RESULTS.csv (K the feedback seed), got 'one=x.csv'"
    assert script.main(["--pair-set", paths[0], "--pair-set", paths[0], "--envs", "sweep-into"]) == 2
    assert capsys.readouterr().err.strip() == "label_draws.py: error: --pair-set: pair set 0 given twice"
    assert script.main(["--pair-set", paths[0], "--envs", "sweep-into", "--seeds", "0", "1", "2", "3"]) == 2
    assert capsys.readouterr().err.strip() == (
        "label_draws.py: error: pair set 0, sweep-into: cuda and mr-linear need seeds [0, 1, 2, 3], both have [0, 1, 2]")


def test_box_close_reward_terms_rebuild_the_envs_reward_and_the_descent_table_reads_them(tmp_path, capsys):
    from sb3_pref.data import OfflineDataset
    from sb3_pref.envs import make_env

    mod = _load("box_close_reward")
    env, rng = make_env("box-close", seed=0), np.random.default_rng(0)
    episodes = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        rows = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
        for t in range(60):  # random moves, the gripper half the time shut
            act = rng.uniform(-1, 1, 4).astype(np.float32)
            nxt, reward, *_ = env.step(act)
            for k, v in zip(rows, (obs, act, reward, nxt, False, t == 59)):
                rows[k].append(v)
            obs = nxt
        episodes.append({k: np.asarray(v) for k, v in rows.items()})
    data = OfflineDataset.from_episodes(episodes)
    terms = mod.terms(data.next_observations, data.actions)
    np.testing.assert_allclose(terms["reward"], data.rewards, atol=1e-4)  # float32 observations: rounding only
    assert terms["reward"].std() > 0.1  # the steps differ, so the match is not of a constant
    shut = mod.terms(data.next_observations, np.concatenate([data.actions[:, :3], np.ones((len(data), 1))], 1))
    assert (shut["grab"] == 1.0).all() and (shut["reward"] >= terms["reward"] - 1e-9).all()

    table = mod.descent(data, heights=(0.05,)).splitlines()
    assert len(table) == 4 and table[2].startswith("| as played") and table[3].startswith("| 0.05 |")
    path = tmp_path / "box.npz"
    data.save(path)
    assert mod.main([str(path), "--last", "1", "--expert", "1"]) == 0
    out = capsys.readouterr().out
    gap = np.linalg.norm(data.next_observations[:, :3] - data.next_observations[:, 4:7] - [0, 0, 0.02], axis=1).min()
    assert f"Over all 2 episodes, the hand's closest approach to the handle: {gap:.3f} m" in out
    assert "| SAC, every step | 60 |" in out and "| expert, above the lid |" in out
    assert mod.main([str(path), "--last", "0"]) == 2
    assert capsys.readouterr().err.strip() == "box_close_reward.py: error: field '--last': must be a positive integer, got 0"
