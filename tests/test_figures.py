"""The scripts of benchmarks/analysis/ and benchmarks/speed/ (plot_benchmark, plot_speed, plot_cuda_heatmap,
plot_grid_setup, cuda_kl_sources, dataset_quality, reward_correlation, surf_threshold, grid_noise, cuda_wrong_pairs,
sac_threads, uncapped_reward_models, ...) and their figures."""

from __future__ import annotations

import importlib.util
import json
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sb3_pref.commands import train as train_cmd
from sb3_pref.zoo import hyperparams

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ROOT / "docs" / "figures"


def _load(name: str):
    """A script of benchmarks/ by its path there without .py, e.g. ``analysis/grid_cost``."""
    spec = importlib.util.spec_from_file_location("benchmarks_" + name.replace("/", "_"), ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_committed_figures_are_small_pngs_and_named_in_the_docs():
    pages = {p.name: p.read_text() for p in (ROOT / "docs").glob("*.md")}
    for figure, page, script in [
        ("figures/cuda_heatmap.png", "augmentation.md", "benchmarks/analysis/plot_cuda_heatmap.py"),
        ("figures/bucket_accuracy.png", "augmentation.md", "benchmarks/analysis/plot_cuda_heatmap.py"),
        ("figures/speed.png", "zoo.md", "benchmarks/speed/plot_speed.py"),
        ("benchmark/curves.png", "benchmark.md", "benchmarks/analysis/plot_benchmark.py"),
        ("benchmark/bars.png", "benchmark.md", "benchmarks/analysis/plot_benchmark.py"),
        ("figures/mr_linear_variants.png", "benchmark.md", "benchmarks/analysis/plot_grid_setup.py"),
        ("figures/gt_budget.png", "benchmark.md", "benchmarks/analysis/plot_grid_setup.py"),
        ("figures/surf_threshold.png", "benchmark.md", "benchmarks/analysis/plot_grid_setup.py"),
    ]:
        path = ROOT / "docs" / figure
        assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size < 200_000, figure
        assert (ROOT / script).is_file() and f"]({figure})" in pages[page] and script in pages[page], (figure, page)


def test_plot_benchmark_from_runs_then_from_curves_csv(tmp_path, capsys):
    """Bars from results.csv alone; curves from the runs' evaluations.npz, which also writes curves.csv; then, the runs
    gone, the same curves from curves.csv; and with neither, curves.png is left alone."""
    script = _load("analysis/plot_benchmark")
    committed = pd.read_csv(ROOT / "docs" / "benchmark" / "results.csv")
    folder = tmp_path / "bench"
    folder.mkdir()
    committed.to_csv(folder / "results.csv", index=False)
    assert script.main(["--dir", str(folder)]) == 0
    assert "curves.png left as it is" in capsys.readouterr().out
    assert (folder / "bars.png").exists() and not (folder / "curves.png").exists()

    rng = np.random.default_rng(0)
    for run in committed["run"]:
        (folder / run).mkdir(parents=True)
        np.savez(folder / run / "evaluations", timesteps=[5000, 10000], results=rng.normal(size=(2, 4)),
                 ep_lengths=np.full((2, 4), 500), successes=rng.random((2, 4)) < 0.5)  # fmt: skip
    assert script.main(["--dir", str(folder)]) == 0
    from_runs, _ = script.read_rows(folder, folder)
    curves = pd.read_csv(folder / "curves.csv")
    assert len(curves) == 2 * len(committed) and list(curves.columns) == script.CURVE_COLUMNS
    assert (folder / "curves.png").stat().st_size > 0
    for run in committed["run"]:
        (folder / run / "evaluations.npz").unlink()
    from_csv, source = script.read_rows(folder, folder)
    assert source.endswith(f"({len(committed)} runs)")
    for a, b in zip(from_runs, from_csv, strict=True):
        assert a["curve_steps"] == b["curve_steps"]
        np.testing.assert_allclose(a["curve_return"], b["curve_return"])
        np.testing.assert_allclose(a["curve_success"], b["curve_success"])
    assert script.main(["--dir", str(tmp_path / "missing")]) == 2


def test_plot_speed_draws_the_latest_run_of_each_benchmark_csv(tmp_path, capsys):
    script = _load("speed/plot_speed")
    harness = sys.modules["harness"]  # plot_speed's own import of benchmarks/speed/harness.py
    machine = {c: "x" for c in harness.MACHINE_COLUMNS} | {"cpu_model": "Toy CPU", "cpu_flags": "avx2", "gpu": "none"}
    results = tmp_path / "speed"

    def run(benchmark, utc, tag, blocks):
        rec = harness.Recorder(benchmark, {"n": 1}, results / f"{benchmark}.csv", tag, machine=machine)
        rec.extend(harness.Measurement(case, b, i, t, 0.5) for b, cases in enumerate(blocks)
                   for i, (case, t) in enumerate(cases))  # fmt: skip
        rows = rec.rows()
        for row in rows:
            row["utc"] = utc
        harness.write_csv(rec.csv_path, rows)

    run("toy_speed", "2026-01-01T00:00:00Z", "", [[("old", 9.0), ("new", 9.0)]])  # superseded by the next run
    run("toy_speed", "2026-01-02T00:00:00Z", "", [[("old", 2.0), ("new", 1.0)], [("new", 3.0), ("old", 4.0)],
                                                  [("old", 3.0), ("new", 2.0)]])  # fmt: skip
    run("ab", "2026-01-01T00:00:00Z", "old@abc", [[("step", 0.002)]])
    run("ab", "2026-01-01T00:01:00Z", "new@worktree", [[("step", 0.001)]])
    assert script.main(["--results", str(results), "--out", str(tmp_path / "speed.png")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "ab: step [old@abc] = 2 ms (best 2, 1 blocks); step [new@worktree] = 1 ms (best 1, 1 blocks)"
    assert lines[1] == "toy_speed: old = 3 s (best 2, 3 blocks); new = 2 s (best 1, 3 blocks)"  # medians of the blocks
    assert (tmp_path / "speed.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "speed.png").stat().st_size < 200_000
    rows = harness.read_csv(results / "toy_speed.csv")
    assert "Toy CPU (x CPUs, avx2, BLAS x), load 0.5-0.5" == script.machine_line(rows)
    assert script.main(["--results", str(tmp_path / "none"), "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err == (f"plot_speed.py: error: {tmp_path / 'none'}: no speed CSV (run a benchmark "
                                       "of benchmarks/speed/ first)\n")  # fmt: skip
    (results / "gemm_routes.csv").write_text("cpu,threads\n")  # a table of its own script: skipped, said so
    assert script.main(["--results", str(results), "--out", str(tmp_path / "y.png")]) == 0
    assert "gemm_routes.csv skipped (its script writes a table of its own)" in capsys.readouterr().err
    (results / "bad.csv").write_text("case,seconds\n")
    assert script.main(["--results", str(results), "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.startswith(f"plot_speed.py: error: {results / 'bad.csv'}: not a speed-harness CSV")
    assert not (tmp_path / "x.png").exists()


def test_plot_cuda_heatmap_small_run(tmp_path, one_thread):
    script = _load("analysis/plot_cuda_heatmap")
    gt = np.array([0.0, 1.0, 2.0, 3.0])
    buckets = np.array([0, 0, 1, 1])
    acc, counts = script.bucket_pair_agreement(gt, buckets, np.array([0, 1, 3]), np.array([2, 3, 1]), 2)
    assert counts.tolist() == [[0, 2], [1, 0]]
    assert acc[0, 1] == 1.0 and acc[1, 0] == 0.0 and np.isnan(acc[0, 0])
    argv = ["--episodes", "60", "--n-feedback", "60", "--epochs", "10", "--n-pairs", "300", "--n-candidates", "500",
            "--out", str(tmp_path)]  # fmt: skip
    assert script.main(argv) == 0
    summary = json.loads((tmp_path / "cuda_figures.json").read_text())
    assert summary["dataset"] == "point-reach" and summary["k"] >= 10 and len(summary["inter_bucket_accuracy"]) == summary["k"]
    first = {p: (tmp_path / p).read_bytes() for p in ("cuda_heatmap.png", "bucket_accuracy.png", "cuda_figures.json")}
    assert script.main(argv) == 0  # fixed seeds: the same bytes
    assert all((tmp_path / p).read_bytes() == data for p, data in first.items())


def test_plot_grid_setup_tables_and_figures_from_small_inputs(tmp_path):
    grid_setup = _load("analysis/plot_grid_setup")
    base = tmp_path / "mr_linear"
    for variant, values in {"e10-raw": [0.1, 0.2, 0.3], "e200-raw": [0.3, 0.5, 0.4]}.items():
        (base / variant).mkdir(parents=True)
        rows = [{"env": "dial-turn", "method": "mr-linear", "seed": s, "success_rate": v} for s, v in enumerate(values)]
        pd.DataFrame(rows).to_csv(base / variant / "results.csv", index=False)
    table = grid_setup.mr_linear_table(base, tmp_path / "variants.png")
    # differences 0.2, 0.3, 0.1 over the same seeds: mean 0.2, t(0.975, 2) * 0.1 / sqrt(3) = 0.248
    assert "| 200 epochs, raw [0, 2] | 0.40 ± 0.08 (n=3) | +0.20 [-0.05, +0.45] |" in table
    assert "| 10 epochs, min-max [0, 1] | - | - |" in table
    assert (tmp_path / "variants.png").read_bytes()[:4] == b"\x89PNG"

    budget = tmp_path / "budget"
    for seed, level in enumerate((0.2, 0.4)):
        run = budget / "runs" / "box-close" / "gt" / f"seed_{seed}"
        run.mkdir(parents=True)
        steps = np.arange(1, 7) * 50_000
        np.savez(run / "evaluations.npz", timesteps=steps, successes=np.full((6, 4), level) * (steps[:, None] / 300_000))
        (run / "summary.json").write_text(json.dumps({"success_rate": 0.3 + level}))  # the final evaluation's own
    table = grid_setup.budget_figure(budget, tmp_path / "budget.png")
    assert "| box-close | 2 | - | - | 0.05 | 0.10 | 0.15 | 0.20 | 0.25 | 0.30 |" in table
    # pooled over each window: 2 seeds x 4 episodes, binomial s.e. sqrt(p (1 - p) / 8); the finals' mean, Table 2's GT
    assert ("| box-close | 0.05 ± 0.08 | 0.10 ± 0.11 | 0.15 ± 0.13 | 0.20 ± 0.14 | 0.25 ± 0.15 | 0.30 ± 0.16 "
            "| 0.60 (n=2) | 0.75 |") in table  # fmt: skip

    surf = tmp_path / "surf.csv"
    cols = ["env", "seed", "method", "tau", "n_pairs", "shortfall", "agreement", "kl"]
    rows = [("box-close", 0, "cuda", None, 9000, 0, 0.9, 0.03), ("box-close", 0, "confidence", 0.9, 10000, 0, 0.95, 0.2),
            ("box-close", 0, "confidence", 0.999, 10000, 0, 0.99, 0.8),
            ("box-close", 0, "bucket_confidence", 0.9, 8000, 2000, 0.93, 0.05),
            ("dial-turn", 0, "cuda", None, 9990, 0, 0.89, 0.024), ("dial-turn", 1, "cuda", None, 9990, 0, 0.87, 0.026),
            ("dial-turn", 0, "confidence", 0.999, 10000, 0, 0.98, 0.34)]  # fmt: skip
    pd.DataFrame(rows, columns=cols).to_csv(surf, index=False)
    table = grid_setup.surf_figure(surf, tmp_path / "surf.png")  # dial-turn has no sweep: not in the figure or table
    assert table.splitlines()[2:] == [
        "| box-close | cuda | - | 9000 | 0 | 0.900 | 0.0300 |",
        "| box-close | confidence | 0.9 | 10000 | 0 | 0.950 | 0.2000 |",
        "| box-close | confidence | 0.999 | 10000 | 0 | 0.990 | 0.8000 |",
        "| box-close | bucket_confidence | 0.9 | 8000 | 2000 | 0.930 | 0.0500 |",
    ]
    assert (tmp_path / "surf.png").read_bytes()[:4] == b"\x89PNG"
    kl, agreement = grid_setup.tables_8_10(surf).split("\n\n")
    # the paper's task order; ours at tau 0.999 and z 3.1 (dial-turn: the mean of two seeds), the paper's in brackets
    assert kl.splitlines()[0] == "| KL to random pairs (Table 8) | box-close | dial-turn |"
    assert kl.splitlines()[2:] == [
        "| CS | 0.800 (0.317) | 0.340 (0.141) |", "| UF | - (0.029) | - (0.036) |",
        "| BS+CS | - (0.013) | - (0.014) |", "| BS+UF (CUDA) | 0.030 (0.012) | 0.025 (0.014) |",
    ]  # fmt: skip
    assert agreement.splitlines()[2] == "| CS | 0.990 (0.985) | 0.980 (0.962) |"


def test_cuda_kl_parts_shortfall_by_distance_and_margin():
    """The filter's missing pairs are split by bucket distance, and its margin is set against the bucket gap."""
    from types import SimpleNamespace

    script = _load("analysis/cuda_kl_sources")
    k = 4
    allocation = np.triu(np.full((k, k), 10), 1)
    shortfall = np.zeros((k, k), dtype=int)
    shortfall[0, 1], shortfall[1, 2], shortfall[2, 3] = 10, 5, 0  # distance 1: 15 of 30
    shortfall[0, 2] = 2  # distance 2: 2 of 20; distance 3 (0, 3): none of 10
    buckets = np.repeat(np.arange(k), 3)
    R = buckets * 2.0 + np.tile([-0.1, 0.0, 0.1], k)  # bucket means 0, 2, 4, 6: gap 2
    aug = SimpleNamespace(k_=k, allocation_=allocation, shortfall_=shortfall, buckets_=buckets, R_=R,
                          u_=np.full(len(R), 0.5), z=3.0)  # fmt: skip
    assert script.shortfall_by_distance(aug) == {"short_d1": 0.5, "short_d2": 0.1, "short_d3+": 0.0}
    assert script.margin_vs_gap(aug) == pytest.approx(
        {"median_u": 0.5, "bucket_gap": 2.0, "margin": 3.0, "margin_over_gap": 1.5}
    )
    rows = [("a", 0, "random", 8000, 0.8, 0.0125, 0.6, 0.2), ("a", 0, "cuda", 8000, 0.9, 0.2, 0.6, 2.5),
            ("b", 0, "cuda", 10000, 0.95, 0.03, 0.1, 0.5)]  # fmt: skip
    table = pd.DataFrame(rows, columns=["env", "seed", "variant", "n_pairs", "agreement", "kl", "offset_share",
                                        "margin_over_gap"])  # fmt: skip
    assert script.markdown(table).splitlines() == [
        "| seed 0 | a | b |", "|---|---|---|",
        "| random pairs | 0.013 / 0.800 (8,000) | - |",
        "| buckets, no filter | - | - |",
        "| CUDA (the grid's) | 0.200 / 0.900 (8,000) | 0.030 / 0.950 |",
        "| CUDA, member offsets removed | - | - |",
        "| CUDA's filter margin 2 z median(u) / gap of neighbouring buckets | 2.50 | 0.50 |",
        "| share of median u² that is the members' offsets | 0.60 | 0.10 |",
    ]  # fmt: skip


def test_dataset_quality_table(tmp_path, capsys):
    from sb3_pref.data import OfflineDataset

    eps = []
    for ret, ok in [(1.0, False), (2.0, True), (3.0, False), (4.0, True)]:
        eps.append({"observations": np.zeros((5, 2)), "actions": np.zeros((5, 1)), "rewards": np.full(5, ret / 5),
                    "next_observations": np.zeros((5, 2)), "timeouts": np.r_[np.zeros(4), 1.0],
                    "successes": np.r_[np.zeros(4), float(ok)]})  # fmt: skip
    path = OfflineDataset.from_episodes(eps, metadata={"name": "toy", "env": "toy-env"}).save(tmp_path / "toy.npz")
    script = _load("analysis/dataset_quality")
    assert script.main([str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    corr = np.corrcoef([1, 2, 3, 4], [0, 1, 0, 1])[0, 1]
    assert len(lines) == 3 and lines[2] == f"| toy-env | toy.npz | 4 | 0.500 | 3 | 2 | 1.00 | {corr:.2f} |"
    assert script.main([str(tmp_path / "missing.npz")]) == 2
    assert capsys.readouterr().err == f"dataset_quality.py: error: {tmp_path / 'missing.npz'}: file not found\n"


def test_surf_threshold_skips_the_score_ensemble_when_every_row_is_in_the_csv(tmp_path, monkeypatch):
    surf = _load("analysis/surf_threshold")
    calls = []

    def score_model(*args):
        calls.append(args)
        raise RuntimeError("fit")

    monkeypatch.setattr(surf, "score_model", score_model)
    rows = [
        {"env": "dial-turn", "seed": 0, "method": m, "tau": t}
        for m, t in [("cuda", None), ("uncertainty", None), ("confidence", 0.9), ("bucket_confidence", 0.9)]
    ]
    out = tmp_path / "surf.csv"
    pd.DataFrame(rows).to_csv(out, index=False)
    assert surf.main(["--envs", "dial-turn", "--seeds", "0", "--taus", "0.9", "--out", str(out)]) == 0
    assert calls == []
    with pytest.raises(RuntimeError, match="fit"):  # one row missing: the ensemble is fitted
        surf.main(["--envs", "dial-turn", "--seeds", "0", "--taus", "0.9", "0.99", "--out", str(out)])
    assert len(calls) == 1


def test_grid_noise_z_pearson_correlation_and_last_rise(tmp_path, capsys):
    script = _load("analysis/grid_noise")
    assert script.z_of_difference(0.6, 0.4, 50) == pytest.approx(0.2 / np.sqrt(0.48 / 50))
    assert script.z_of_difference(1.0, 1.0, 50) is None
    rows = []
    for env, gt, mr, cuda, p_mr, p_cuda in [("a", (0.9, 0.7), (0.5, 0.4), (0.9, 0.5), 0.5, 0.8),
                                            ("b", (1.0, 1.0), (1.0, 0.2), (1.0, 0.3), 0.6, 0.6)]:  # fmt: skip
        for seed in (0, 1):
            for method, rate, pearson in [("gt", gt[seed], None), ("mr-linear", mr[seed], p_mr),
                                          ("cuda", cuda[seed], p_cuda + 0.1 * seed)]:  # fmt: skip
                run = f"runs/{env}/{method}/seed_{seed}"
                (tmp_path / run).mkdir(parents=True)
                np.savez(
                    tmp_path / run / "evaluations.npz",
                    timesteps=np.array([1, 2]),
                    results=np.zeros((2, 4)),
                    successes=np.array([[0, 0, 0, 0], [1, 1, 0, 0]]) if method == "cuda" else np.zeros((2, 4)),
                )
                rows.append({"env": env, "method": method, "seed": seed, "success_rate": rate, "run": run,
                             "reward_pearson": pearson})  # fmt: skip
    pd.DataFrame(rows).to_csv(tmp_path / "results.csv", index=False)
    assert script.main(["--results", str(tmp_path / "results.csv")]) == 0
    out = capsys.readouterr().out
    z = 0.4 / np.sqrt((0.09 + 0.25) / 50)
    assert f"| a | 0 | +0.40 | {z:+.2f} | +0.300 | 0.20 |" in out  # GT's spread on a: 0.9 - 0.7
    assert "| b | 0 | +0.00 | - | +0.000 | 0.00 |" in out  # both at 1.0: no spread, no z
    assert "4 (task, seed) pairs; |z| > 1.96 on 1 of the 3 with a spread (1 for cuda, 0 against;" in out
    diffs, pdiffs = [0.4, 0.1, 0.0, 0.1], [0.3, 0.4, 0.0, 0.1]
    assert f"over 4 pairs: {np.corrcoef(diffs, pdiffs)[0, 1]:+.2f}." in out
    assert "| cuda | +0.500 | 4 |" in out and "| gt | +0.000 | 4 |" in out
    assert script.main(["--results", str(tmp_path / "results.csv"), "--baseline", "mr-exp"]) == 2
    assert capsys.readouterr().err == "error: no (task, seed) on which both 'cuda' and 'mr-exp' finished\n"
    assert script.main(["--results", str(tmp_path / "missing.csv")]) == 2
    assert capsys.readouterr().err == f"error: --results {tmp_path / 'missing.csv'}: no such file\n"


def test_cuda_wrong_pairs_variants_and_rows(tmp_path, monkeypatch, capsys):
    from conftest import linear_reward_dataset, return_prefs

    from sb3_pref.data.preferences import PreferenceDataset
    from sb3_pref.data.teacher import ScriptedTeacher

    script = _load("analysis/cuda_wrong_pairs")
    ds = linear_reward_dataset(n_episodes=10, length=40)
    truth = return_prefs(ds, 200, 10, seed=1)
    flipped = np.arange(200) % 5 == 0
    aug = PreferenceDataset(truth.episode_1, truth.start_1, truth.episode_2, truth.start_2,
                            np.where(flipped, 1 - truth.mu, truth.mu), length_1=10, source="aug:cuda", dataset=ds)  # fmt: skip
    assert np.array_equal(script.wrong_by_gt(aug), flipped)
    oracle = script.changed_pairs(aug, "oracle")
    assert len(oracle) == 160 and np.array_equal(oracle.mu, truth.mu[~flipped])
    dropped = script.changed_pairs(aug, "random-drop", seed=3)
    assert len(dropped) == 160 and script.wrong_by_gt(dropped).sum() > 0
    assert np.array_equal(dropped.episode_1, script.changed_pairs(aug, "random-drop", seed=3).episode_1)
    teacher = ScriptedTeacher(segment_length=10, tie_ratio=0.3)
    ties = script.changed_pairs(aug, "teacher-ties", teacher=teacher)
    d = ds.segment_returns(aug.episode_2, aug.start_2, 10) - ds.segment_returns(aug.episode_1, aug.start_1, 10)
    is_tie = np.abs(d) < 3.0
    assert 0 < is_tie.sum() < 200 and np.array_equal(ties.mu == 0.5, is_tie)
    assert np.array_equal(ties.mu[~is_tie], aug.mu[~is_tie])
    for variant in ("unchanged", "uncapped"):  # the pairs as they are: uncapped changes only the training
        assert script.changed_pairs(aug, variant) is aug
    unknown = "unknown variant 'best'; choose one of oracle, random-drop, teacher-ties, unchanged, uncapped"
    with pytest.raises(script.OracleError, match=unknown):
        script.changed_pairs(aug, "best")
    labeled = return_prefs(ds, 20, 10, seed=2, tie=3.0)
    f = script.describe(labeled, aug, teacher)
    assert f["labeled_ties"] == np.mean(labeled.mu == 0.5) and f["near_tie"] == is_tie.mean() and f["wrong"] == 0.2
    assert f["wrong_near_tie"] == np.mean(flipped & is_tie) and f["wrong_far"] == np.mean(flipped & ~is_tie)
    assert f["median_dr_wrong"] == pytest.approx(np.median(np.abs(d[flipped])))

    # main: the grid's CUDA and MR-linear runs found, one row per variant, training replaced by a stand-in
    grid = tmp_path / "grid"
    for method, rate in (("cuda", 0.4), ("mr-linear", 0.7)):
        run = grid / "runs" / "toy" / method / "seed_0" / "iql" / "toy_1"
        run.mkdir(parents=True)
        (run / "summary.json").write_text(json.dumps({"success_rate": rate}))
    cuda_run = grid / "runs" / "toy" / "cuda" / "seed_0" / "iql" / "toy_1"
    truth.subset(np.arange(20)).save(cuda_run / "feedback.csv")
    aug.save(cuda_run / "augmented_preferences.csv")
    (cuda_run / "config.yml").write_text(f"env: toy\ndataset: {ds.save(tmp_path / 'toy.npz')}\n"
                                         "feedback: {teacher: {tie_ratio: 0.3}}\n")  # fmt: skip
    seen, trained_with = [], []

    def fake_train(env, seed, pairs_file, folder, params=()):
        seen.append(len(PreferenceDataset.load(pairs_file, ds)))
        trained_with.append(params)
        (folder / "iql" / "toy_1").mkdir(parents=True)
        (folder / "iql" / "toy_1" / "summary.json").write_text(json.dumps({"success_rate": 0.5, "reward_pearson": 0.9}))
        return folder / "iql" / "toy_1"

    # the real train's command line: uncapped's -params resolve to a reward model without the grid's step cap
    commands = []

    def fake_run(cmd, **kwargs):
        commands.append(cmd)
        (Path(cmd[cmd.index("-f") + 1]) / "iql" / "sweep_1").mkdir(parents=True)
        (Path(cmd[cmd.index("-f") + 1]) / "iql" / "sweep_1" / "summary.json").write_text("{}")
        return types.SimpleNamespace(returncode=0)

    monkeypatch.setattr(script.subprocess, "run", fake_run)
    for name, params in (("capped", ()), ("uncapped", script.TRAIN_PARAMS["uncapped"])):
        (tmp_path / name).mkdir()
        script.train("sweep", 1, tmp_path / "pairs.csv", tmp_path / name, params)
    resolved = [hyperparams.resolve_config(train_cmd.build_parser().parse_args(cmd[3:]))[0] for cmd in commands]
    kwargs = [c.pipeline.reward.model_kwargs() for c in resolved]  # what RewardEnsemble is built with
    assert [k["max_steps"] for k in kwargs] == [3200, None] and kwargs[1]["n_epochs"] == 200
    assert commands[1][-2:] == ["-params", "reward.max_steps:null"] and "-params" not in commands[0]
    assert script.train("sweep", 1, tmp_path / "pairs.csv", tmp_path / "capped") == tmp_path / "capped" / "iql" / "sweep_1"
    assert len(commands) == 2  # a finished run is not trained again

    monkeypatch.setattr(script, "train", fake_train)
    assert script.main(["--grid", str(grid), "--envs", "toy", "--seeds", "0", "--describe"]) == 0
    g = script.describe(truth.subset(np.arange(20)), aug, teacher)
    assert f"| toy | 0 | {g['labeled_ties']:.2f} | {g['near_tie']:.2f} | 0.200 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main(["--grid", str(grid), "--envs", "toy", "--seeds", "0"])
    assert "--out and --results are required (unless --describe)" in capsys.readouterr().err
    argv = ["--grid", str(grid), "--envs", "toy", "--seeds", "0", "--out", str(tmp_path / "out"),
            "--results", str(tmp_path / "rows.csv"), "--variants", "oracle", "teacher-ties", "uncapped"]  # fmt: skip
    assert script.main(argv) == 0
    assert seen == [20 + 160, 20 + 200, 20 + 200]
    assert trained_with == [(), (), ("reward.max_steps:null",)]
    rows = pd.read_csv(tmp_path / "rows.csv")
    assert rows[["variant", "augmented", "ties", "wrong_in_cuda"]].values.tolist() == [
        ["oracle", 160, 0, 40], ["teacher-ties", 200, int(is_tie.sum()), 40], ["uncapped", 200, 0, 40]]  # fmt: skip
    assert rows[["success_rate", "cuda_success", "mr_linear_success"]].values.tolist() == [[0.5, 0.4, 0.7]] * 3
    assert script.main(argv) == 0 and seen == [180, 220, 220]  # rows already in the CSV are not run again
    capsys.readouterr()
    assert script.main([*argv[:-4], "--variants", "best"]) == 2
    assert capsys.readouterr().err == f"error: {unknown}\n"
    assert script.main([*argv[:4], "--seeds", "1", *argv[6:]]) == 2
    assert capsys.readouterr().err == f"error: no finished cuda run of toy seed 1 under {grid / 'runs'}\n"
    (cuda_run / "config.yml").write_text("env: !!python/object/apply:os.system [echo hi]\n")
    assert script.main(["--grid", str(grid), "--envs", "toy", "--seeds", "0", "--describe"]) == 1
    printed = capsys.readouterr()
    assert printed.out == "" and printed.err.startswith(f"error: {cuda_run / 'config.yml'}: not plain YAML (")


def test_sac_threads_finds_the_first_different_step(tmp_path, monkeypatch, capsys, one_thread):
    import dataclasses

    from conftest import linear_reward_dataset

    script = _load("speed/sac_threads")
    a = linear_reward_dataset(n_episodes=3, length=20)
    assert script.first_difference(a, a) is None
    actions = a.actions.copy()
    actions[37, 1] += 1e-7
    assert script.first_difference(a, dataclasses.replace(a, actions=actions)) == 37
    shorter = a.subset(np.arange(2))
    assert script.first_difference(a, shorter) == len(shorter) == 40  # the same rows, then one buffer ends
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    argv = ["--env", "Pendulum-v1", "--steps", "120", "--learning-starts", "100", "--threads", "1", "1"]
    assert script.main(argv) == 0
    assert capsys.readouterr().out == (
        "Pendulum-v1 seed 0, 1 torch thread(s): identical arrays (against 1 thread(s))\n" * 2
    )
    assert not (tmp_path / "data").exists()  # collected into a temporary folder, nothing cached
    assert script.main([*argv[:-3], "--threads", "1", "0"]) == 2
    assert capsys.readouterr().err == "sac_threads.py: error: --threads: a thread count must be >= 1, got 0\n"


def test_uncapped_reward_models_pairs_the_uncapped_runs_with_the_grids(tmp_path, capsys):
    pytest.importorskip("rliable")
    script = _load("analysis/uncapped_reward_models")
    grid, uncapped = [], []
    rates = {"a": {"mr-linear": (0.5, 0.4, 0.3), "cuda": (0.6, 0.5, 0.2)},
             "b": {"mr-linear": (0.9, 0.8, 0.7), "cuda": (0.7, 0.6, 0.9)}}
    for env, by_method in rates.items():
        for method, values in by_method.items():
            grid += [{"env": env, "method": method, "seed": s, "success_rate": v} for s, v in enumerate(values)]
    for env, values in (("a", (0.8, 0.9)), ("b", (0.75, 0.8))):  # seeds 1 and 2 only
        uncapped += [{"env": env, "method": "cuda", "seed": s, "success_rate": v} for s, v in zip((1, 2), values, strict=True)]
    pd.DataFrame(grid).to_csv(tmp_path / "grid.csv", index=False)
    pd.DataFrame(uncapped).to_csv(tmp_path / "uncapped.csv", index=False)
    argv = ["--grid", str(tmp_path / "grid.csv"), "--uncapped", str(tmp_path / "uncapped.csv"),
            "--out", str(tmp_path / "out"), "--bootstrap-reps", "50"]  # fmt: skip
    assert script.main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("2 tasks x seeds 1, 2: ")
    # pooled over the 4 (task, seed) pairs: uncapped - capped cuda +0.3, +0.7, +0.15, -0.1; seed 2 alone +0.7, -0.1
    d = np.array([0.3, 0.7, 0.15, -0.1])
    lo, hi = d.mean() + np.array([-1, 1]) * 3.182446 * d.std(ddof=1) / 2
    assert f"| cuda | all | +0.26 [{lo:+.2f}, {hi:+.2f}] (n=4) | 3 / 1 / 0 |" in out
    assert "| cuda | 2 | +0.30 [" in out and "(n=2) | 1 / 1 / 0 |" in out
    assert "| mr-linear | 1 | +0.17 [" in out and "(n=2) | 1 / 1 / 0 |" in out  # 0.8 - 0.4, 0.75 - 0.8
    result = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert result["methods"] == ["mr-linear", "cuda", "cuda-uncapped"]
    for env, (d1, d2) in (("a", (0.8 - 0.5, 0.9 - 0.2)), ("b", (0.75 - 0.6, 0.8 - 0.9))):  # paired with capped cuda
        paired = result["per_task"][env]["paired"]["cuda-uncapped"]
        assert result["per_task"][env]["vs"] == "cuda"
        assert paired["seeds"] == [1, 2] and paired["mean"] == pytest.approx((d1 + d2) / 2)
    assert result["per_task"]["a"]["methods"]["mr-linear"]["seeds"] == [1, 2]  # seed 0 left out: no uncapped run
    assert "CUDA, reward model uncapped" in (tmp_path / "out" / "stats.md").read_text()
    # cuda_wrong_pairs.py's uncapped runs fill a task the uncapped results.csv lacks; its other variants, and a task and
    # seed the results.csv has, are not taken
    oracle = pd.DataFrame([{"env": "b", "seed": 0, "variant": "uncapped", "success_rate": 0.95},
                           {"env": "b", "seed": 0, "variant": "unchanged", "success_rate": 0.7},
                           {"env": "a", "seed": 1, "variant": "uncapped", "success_rate": 0.1}])  # fmt: skip
    oracle.to_csv(tmp_path / "oracle.csv", index=False)
    assert script.main([*argv, "--oracle", str(tmp_path / "oracle.csv")]) == 0
    assert capsys.readouterr().out.startswith("2 tasks x seeds 0, 1, 2: ")
    result = json.loads((tmp_path / "out" / "stats.json").read_text())
    paired = result["per_task"]["b"]["paired"]["cuda-uncapped"]
    assert paired["seeds"] == [0, 1, 2] and paired["mean"] == pytest.approx((0.95 - 0.7 + 0.75 - 0.6 + 0.8 - 0.9) / 3)
    assert result["per_task"]["a"]["paired"]["cuda-uncapped"]["mean"] == pytest.approx((0.3 + 0.7) / 2)
    oracle.drop(columns="variant").to_csv(tmp_path / "bad.csv", index=False)
    assert script.main([*argv, "--oracle", str(tmp_path / "bad.csv")]) == 2
    assert capsys.readouterr().err == (
        f"uncapped_reward_models.py: error: --oracle {tmp_path / 'bad.csv'}: no column variant (cuda_wrong_pairs.py writes them)\n")
    # the reward's shape: only cuda rows on pairs both CSVs hold; each column's means and how often it fell
    cols = {"pearson": (0.8, 0.6), "within_episode_pearson": (0.4, 0.5), "reward_p95": (0.1, 1.0)}
    capped_shape = pd.DataFrame([{"env": "a", "seed": 1, "method": "cuda", **{c: v[0] for c, v in cols.items()}},
                                 {"env": "a", "seed": 1, "method": "mr-linear", **{c: 9.0 for c in cols}},
                                 {"env": "b", "seed": 2, "method": "cuda", **{c: 0.3 for c in cols}}])  # fmt: skip
    capped_shape.to_csv(tmp_path / "shape.csv", index=False)
    pd.DataFrame([{"env": "a", "seed": 1, "method": "cuda", **{c: v[1] for c, v in cols.items()}}]).to_csv(
        tmp_path / "shape_u.csv", index=False)
    shape = ["--shape", str(tmp_path / "shape.csv"), "--shape-uncapped", str(tmp_path / "shape_u.csv")]
    assert script.main([*argv, *shape]) == 0
    out = capsys.readouterr().out
    assert "| reward, capped -> uncapped (1 pairs) | capped | uncapped | lower on |" in out
    assert "| pearson | 0.800 | 0.600 | 1 |" in out and "| within_episode_pearson | 0.400 | 0.500 | 0 |" in out
    assert script.main([*argv, shape[0], shape[1]]) == 2
    assert capsys.readouterr().err == "uncapped_reward_models.py: error: --shape and --shape-uncapped go together\n"
    capped_shape.drop(columns="reward_p95").to_csv(tmp_path / "shape.csv", index=False)
    assert script.main([*argv, *shape]) == 2
    assert capsys.readouterr().err == (f"uncapped_reward_models.py: error: --shape {tmp_path / 'shape.csv'}: no column reward_p95 "
                                       "(reward_correlation.py writes them)\n")  # fmt: skip
    uncapped.append({"env": "c", "method": "cuda", "seed": 1, "success_rate": 0.5})
    pd.DataFrame(uncapped).to_csv(tmp_path / "uncapped.csv", index=False)
    assert script.main(argv) == 2
    assert capsys.readouterr().err == "uncapped_reward_models.py: error: --grid: no cuda run of c seed 1 to pair with the uncapped one\n"


def test_reward_profile_splits_a_fit_into_matmuls_and_the_rest(capsys, one_thread):
    script = _load("speed/reward_profile")
    out = script.main(["--threads", "1", "--pairs", "64", "--epochs", "1", "--precision", "fp32"])
    assert out["matmul_s"] > 0 and out["other_s"] > 0
    assert out["fused_bound"] == pytest.approx(1 / out["matmul_share"])
    assert out["fused_bound"] == pytest.approx((out["matmul_s"] + out["other_s"]) / out["matmul_s"])
    printed = capsys.readouterr().out
    assert printed.startswith("3 x MR-linear, 64 pairs, 1 epochs, 1 thread(s), fp32\n")
    assert "aten::bmm" in printed and f"at most {out['fused_bound']:.2f}x" in printed
    assert script.shares({"aten::bmm": 3.0, "aten::relu": 1.0}) == {
        "matmul_s": 3.0, "other_s": 1.0, "matmul_share": 0.75, "fused_bound": 4 / 3}  # fmt: skip
    with pytest.raises(ValueError, match=r"^the profile holds no matmul: nothing was trained$"):
        script.shares({"aten::relu": 1.0})
    with pytest.raises(SystemExit):
        script.main(["--pairs", "0"])
    assert capsys.readouterr().err.endswith("reward_profile.py: error: --pairs must be at least 1, got 0\n")


def test_zero_reward_zeroes_only_the_rewards_and_reuses_finished_runs(tmp_path, capsys, monkeypatch):
    import yaml

    from sb3_pref.data import OfflineDataset

    script = _load("analysis/zero_reward")
    rng = np.random.default_rng(0)
    eps = [{"observations": rng.normal(size=(10, 3)).astype(np.float32), "actions": rng.normal(size=(10, 2)),
            "rewards": rng.uniform(0, 5, 10), "next_observations": rng.normal(size=(10, 3)),
            "timeouts": np.r_[np.zeros(9), 1.0], "successes": np.zeros(10)} for _ in range(3)]  # fmt: skip
    ds = OfflineDataset.from_episodes(eps, metadata={"env": "toy-env"})
    zero = script.zeroed(ds)
    assert zero.rewards.dtype == ds.rewards.dtype and not zero.rewards.any() and ds.rewards.all()  # a copy
    for name in ("observations", "actions", "next_observations", "timeouts", "successes", "episode_starts"):
        assert getattr(zero, name).tobytes() == getattr(ds, name).tobytes()

    grid, out = tmp_path / "grid", tmp_path / "zero"
    argv = ["--grid", str(grid), "--envs", "toy-env", "--seeds", "1", "--out", str(out),
            "--results", str(tmp_path / "zero.csv")]  # fmt: skip
    assert script.main(argv) == 2  # no GT run of the grid: nothing written
    gt_runs = grid / "runs" / "toy-env" / "gt" / "seed_1"
    assert capsys.readouterr().err == (f"zero_reward.py: error: no GT run of toy-env seed 1 under {grid / 'runs'} "
                                       "(its config.yml names the dataset)\n")  # fmt: skip
    assert not out.exists() and not (tmp_path / "zero.csv").exists()

    source = gt_runs / "iql" / "toy-env_1"
    source.mkdir(parents=True)
    (source / "config.yml").write_text(yaml.safe_dump({"env": "toy-env", "dataset": str(ds.save(tmp_path / "toy.npz"))}))
    trained = []

    def fake_run(cmd, stdout, stderr):  # stands in for sb3_pref.commands.train: records the command, writes what a run writes
        trained.append(cmd)
        folder = Path(cmd[cmd.index("-f") + 1]) / "iql" / "toy-env_1"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"success_rate": 0.25, "mean_return": 3.5}))
        return types.SimpleNamespace(returncode=0)

    monkeypatch.setattr(script.subprocess, "run", fake_run)
    assert script.main(argv) == 0
    data = out / "datasets" / "toy-env.npz"
    assert trained == [[*script.TRAIN, "--algo", "iql", "--env", "toy-env", "--seed", "1", "-f",
                        str(out / "runs" / "toy-env" / "seed_1"), "--augment", "none", "--reward", "gt",
                        "--dataset", str(data), "-conf", "iql_grid"]]  # fmt: skip
    saved = OfflineDataset.load(data)
    assert not saved.rewards.any() and saved.observations.tobytes() == ds.observations.tobytes()
    table = pd.read_csv(tmp_path / "zero.csv")
    assert table[["env", "seed", "success_rate", "mean_return"]].values.tolist() == [["toy-env", 1, 0.25, 3.5]]
    assert script.main(argv) == 0 and len(trained) == 1  # finished: read back, not trained again
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "zero.csv"), table)


def test_collapse_splits_the_paired_difference_by_the_baselines_collapse(tmp_path, capsys):
    script = _load("analysis/reward_collapse")
    shape = pd.DataFrame({"env": ["a", "a", "b", "b", "c", "c"], "method": ["cuda", "mr-linear"] * 3,
                          "seed": [1] * 6, "reward_p95": [1.2, 0.01, 0.9, 1.5, 0.05, 0.10]})  # fmt: skip
    grid = pd.DataFrame({"env": ["a", "a", "b", "b", "c", "c", "d"], "method": ["cuda", "mr-linear"] * 3 + ["gt"],
                         "seed": [1] * 7, "success_rate": [0.6, 0.3, 0.5, 0.7, 0.4, 0.2, 0.9]})  # fmt: skip
    zero = pd.DataFrame({"env": ["a", "c"], "seed": [1, 1], "success_rate": [0.32, 0.18]})
    for name, table in [("shape", shape), ("grid", grid), ("zero", zero)]:
        table.to_csv(tmp_path / f"{name}.csv", index=False)
    argv = ["--shape", str(tmp_path / "shape.csv"), "--grid", str(tmp_path / "grid.csv")]
    assert script.main([*argv, "--zero", str(tmp_path / "zero.csv")]) == 0
    out = capsys.readouterr().out
    assert "| cuda | 1 | 3 |" in out and "| mr-linear | 2 | 3 |" in out
    assert "| a | mr-linear | 1 | 0.010 | 0.30 | 0.32 |" in out and "| c | cuda | 1 | 0.050 | 0.40 | 0.18 |" in out
    assert "| b |" not in out.split("| task |")[1].split("| cuda - mr-linear")[0]  # b collapsed for neither
    # a: +0.3 and c: +0.2 where MR-linear collapsed; b: -0.2 where it did not
    d = script.paired(script.runs(shape, grid, 0.15), "cuda", "mr-linear").set_index("env")
    assert d.difference.round(6).to_dict() == {"a": 0.3, "b": -0.2, "c": 0.2}
    assert d.baseline_collapsed.to_dict() == {"a": True, "b": False, "c": True}
    half = 12.706205 * np.std([0.3, 0.2], ddof=1) / np.sqrt(2)
    assert f"| mr-linear's reward collapsed | +0.25 [{0.25 - half:+.2f}, {0.25 + half:+.2f}] (n=2) |" in out
    assert "| mr-linear's reward not collapsed | -0.20 (n=1) |" in out
    assert script.main([*argv, "--threshold", "0.02"]) == 0  # only a's MR-linear below 0.02; no floor column values
    out = capsys.readouterr().out
    assert "| a | mr-linear | 1 | 0.010 | 0.30 | - |" in out and "| c | cuda" not in out
    assert script.main([*argv, "--threshold", "nan"]) == 2
    assert capsys.readouterr().err == "reward_collapse.py: error: --threshold must be a positive number, got nan\n"
    assert script.main(["--shape", str(tmp_path / "grid.csv"), "--grid", str(tmp_path / "grid.csv")]) == 2
    assert capsys.readouterr().err == f"reward_collapse.py: error: {tmp_path / 'grid.csv'}: no column reward_p95\n"
    assert script.main(["--shape", str(tmp_path / "none.csv"), "--grid", str(tmp_path / "grid.csv")]) == 2
    assert capsys.readouterr().err == f"reward_collapse.py: error: {tmp_path / 'none.csv'}: no such file\n"
