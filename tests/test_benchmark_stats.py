"""zoo/benchmark.py's statistics (sb3_pref.zoo.stats: rliable IQM / mean / probability of improvement / profiles,
per-task paired differences) and --results."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sb3_pref.commands.benchmark import main as bench_main
from sb3_pref.zoo import benchmark as bench
from sb3_pref.zoo import stats

ROOT = Path(__file__).resolve().parent.parent
REPS = 200  # small: the intervals' values are not checked against a table, only their properties

needs_rliable = pytest.mark.skipif(
    __import__("importlib").util.find_spec("rliable") is None, reason="rliable is not installed (the stats extra)"
)


def _rows(table: dict[tuple[str, str], list[float | None]], key: str = "success_rate") -> list[dict]:
    """Results rows from {(env, method): [score of seed 0, seed 1, ...]} (None: that seed did not finish)."""
    rows = []
    for (env, method), values in table.items():
        for seed, v in enumerate(values):
            if v is None:
                continue
            rows.append({"env": env, "method": method, "seed": seed, "success_rate": None, "mean_return": None,
                         key: v, "agreement": None, "kl": None})  # fmt: skip
    return rows


GRID = {
    ("a", "mr-linear"): [0.0, 0.2, 0.1, 0.3], ("b", "mr-linear"): [0.5, 0.4, 0.6, 0.5],
    ("a", "cuda"): [0.3, 0.4, 0.2, 0.5], ("b", "cuda"): [0.7, 0.6, 0.9, None],  # seed 3 missing on b
    ("a", "gt"): [1.0, 0.9, 1.0, 1.0], ("b", "gt"): [1.0, 1.0, 1.0, 1.0],
}  # fmt: skip
METRIC = {"a": "success_rate", "b": "success_rate"}


@needs_rliable
def test_stats_values_missing_seeds_and_determinism():
    rows = _rows(GRID)
    methods = ["gt", "mr-linear", "cuda"]
    s = stats.compute(rows, ["a", "b"], methods, METRIC, reps=REPS)
    assert s == stats.compute(rows, ["a", "b"], methods, METRIC, reps=REPS)  # fixed bootstrap seed
    assert s != stats.compute(rows, ["a", "b"], methods, METRIC, reps=REPS, seed=1)
    (group,) = s["aggregate"]
    assert group["envs"] == ["a", "b"] and list(group["methods"]) == methods
    cuda = group["methods"]["cuda"]
    # cuda: seed 3 missing on b -> its aggregate uses seeds 0-2 on both tasks (equal runs per task)
    assert cuda["seeds"] == [0, 1, 2] and cuda["n_runs"] == 6 and group["left_out"] == {"cuda": {"a": [3]}}
    scores = np.array([[0.3, 0.7], [0.4, 0.6], [0.2, 0.9]])
    from scipy.stats import trim_mean

    assert cuda["mean"]["value"] == pytest.approx(scores.mean())
    assert cuda["iqm"]["value"] == pytest.approx(trim_mean(scores.ravel(), 0.25))
    for e in group["methods"].values():
        for k in ("iqm", "mean"):
            lo, hi = e[k]["ci"]
            assert lo <= e[k]["value"] <= hi
    assert group["methods"]["gt"]["mean"]["ci"][1] <= 1.0 and group["methods"]["mr-linear"]["seeds"] == [0, 1, 2, 3]
    # P(cuda > X) over the seeds both completed (0-2): Mann-Whitney per task, ties one half, averaged over tasks
    poi = group["probability_of_improvement"]
    assert poi["of"] == "cuda" and set(poi["over"]) == {"gt", "mr-linear"}
    mr = np.array([[0.0, 0.5], [0.2, 0.4], [0.1, 0.6]])
    x, y = scores[:, None, :], mr[None, :, :]  # every pair of runs of a task
    wins = np.mean(x > y, axis=(0, 1)) + 0.5 * np.mean(x == y, axis=(0, 1))
    expected = np.mean(wins)
    assert poi["over"]["mr-linear"]["value"] == pytest.approx(expected) and poi["over"]["mr-linear"]["seeds"] == [0, 1, 2]
    lo, hi = poi["over"]["gt"]["ci"]
    assert poi["over"]["gt"]["value"] < 0.5 and 0.0 <= lo <= hi <= 0.5
    # profiles: fraction of runs above tau, from 1 at tau=0 (no zero score) down to 0 at tau=1
    prof = group["profiles"]
    assert prof["tau"][0] == 0.0 and prof["tau"][-1] == 1.0 and len(prof["tau"]) == stats.PROFILE_POINTS
    assert prof["cuda"]["fraction"][0] == 1.0 and prof["cuda"]["fraction"][-1] == 0.0
    c = prof["cuda"]
    assert all(lo <= f <= hi for lo, f, hi in zip(c["ci_low"], c["fraction"], c["ci_high"], strict=True))
    # per task: mean +/- sample std (ddof=1) of every finished seed; paired difference to mr-linear with a t-interval
    b = s["per_task"]["b"]
    assert b["methods"]["cuda"]["seeds"] == [0, 1, 2]
    assert b["methods"]["cuda"]["std"] == pytest.approx(np.std([0.7, 0.6, 0.9], ddof=1))
    d = np.array([0.7, 0.6, 0.9]) - np.array([0.5, 0.4, 0.6])
    from scipy import stats as st

    half = st.t.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)
    paired = b["paired"]["cuda"]
    assert paired["seeds"] == [0, 1, 2] and paired["mean"] == pytest.approx(d.mean())
    assert paired["ci"] == pytest.approx([d.mean() - half, d.mean() + half])
    assert "mr-linear" not in b["paired"]
    md = stats.to_markdown(s, bench.LABELS)
    assert "| CUDA | 6 | 0, 1, 2 |" in md and "| MR-linear | 8 | 0, 1, 2, 3 |" in md
    assert "P(CUDA > X)" in md and "## Per task: paired difference to MR-linear" in md
    assert "cuda: its aggregate over the success rate tasks uses seeds [0, 1, 2]" in md and "seed 3 on a" in md
    json.dumps(s, allow_nan=False)


@needs_rliable
def test_paired_difference_the_same_on_every_seed_is_not_shown_as_certain():
    """Both methods succeed in every episode of every seed: the t-interval [0, 0] is shown as 'same on every seed'."""
    grid = {("a", "mr-linear"): [1.0, 1.0, 1.0], ("a", "cuda"): [1.0, 1.0, 1.0], ("a", "gt"): [0.9, 1.0, 0.8]}
    s = stats.compute(_rows(grid), ["a"], ["gt", "mr-linear", "cuda"], {"a": "success_rate"}, reps=REPS)
    cuda, gt = s["per_task"]["a"]["paired"]["cuda"], s["per_task"]["a"]["paired"]["gt"]
    assert cuda["equal"] and cuda["ci"] == pytest.approx([0.0, 0.0]) and not gt["equal"]
    md = stats.to_markdown(s, bench.LABELS)
    assert "| CUDA | +0.00 same on every seed (n=3) |" in md
    lo, hi = gt["ci"]
    assert f"| Ground Truth | -0.10 [{lo:.2f}, {hi:.2f}] (n=3) |" in md and lo < -0.1 < hi


def test_tables_give_the_sample_std_and_none_for_one_seed():
    """table.md and stats.md's per-task table: mean ± the sample std (ddof=1), said in the header; one seed, no std."""
    assert stats.sample_std([0.2, 0.6]) == pytest.approx(0.2828427) and stats.sample_std([0.5]) is None
    assert stats.sample_std([0.5, 0.5]) == 0.0
    rows = _rows({("a", "cuda"): [0.2, 0.6], ("a", "gt"): [0.5], ("a", "mr-linear"): [0.3, 0.3]})
    lines = bench.to_markdown(bench.aggregate(rows, ["a"], ["gt", "mr-linear", "cuda"]), ["a"]).splitlines()
    assert lines[0].startswith("| Method (mean ± sample std over seeds) | a (success) |")
    assert "| CUDA | 0.40 ± 0.28 (n=2) | 0.40 | - | - |" in lines  # the population std would be 0.20
    assert "| Ground Truth | 0.50 (n=1) | 0.50 | - | - |" in lines
    assert "| MR-linear | 0.30 ± 0.00 (n=2) | 0.30 | - | - |" in lines
    assert stats.per_task_cell(None, None, 0, 2) == "-"


def test_results_seeds_filter_keeps_only_those_seeds(tmp_path, capsys):
    """--results with --seeds 0 1: the tables are those of seeds 0-1 (the committed grid keeps more seeds of some
    tasks; the page's table names the seeds it shows)."""
    csv = tmp_path / "results.csv"
    import pandas as pd

    pd.DataFrame([{"env": "box-close", "method": "cuda", "seed": s, "success_rate": v, "mean_return": 1.0,
                   "agreement": 0.9, "kl": 0.02} for s, v in enumerate([0.2, 0.4, 1.0])]).to_csv(csv, index=False)  # fmt: skip
    out = tmp_path / "agg"
    argv = ["--envs", "box-close", "--methods", "cuda", "--seeds", "0", "1", "--out", str(out), "--results", str(csv),
            "--bootstrap-reps", "10"]  # fmt: skip
    assert bench_main(argv) == 0
    assert "(1 other rows left out: not in --envs, --methods, --seeds)" in capsys.readouterr().out
    assert "| CUDA | 0.30 ± 0.14 (n=2) | 0.30 | 0.90 | 0.020 |" in (out / "table.md").read_text()


@needs_rliable
def test_one_seed_per_task_gives_no_interval(tmp_path):
    """One run per task: every bootstrap resample is the sample itself, so the intervals are left undefined (not
    [x, x]), said so in the notes, and the figures draw the points alone."""
    grid = {("a", "mr-linear"): [0.2], ("b", "mr-linear"): [0.6], ("a", "cuda"): [0.4], ("b", "cuda"): [0.5]}
    paths = stats.write(tmp_path, _rows(grid), ["a", "b"], ["mr-linear", "cuda"], METRIC, reps=REPS, labels=bench.LABELS)
    s = json.loads(paths["stats.json"].read_text())
    (group,) = s["aggregate"]
    cuda = group["methods"]["cuda"]
    assert cuda["mean"]["value"] == pytest.approx(0.45) and cuda["mean"]["ci"] == [None, None]
    assert cuda["iqm"]["ci"] == [None, None] and None in group["profiles"]["cuda"]["ci_low"]
    poi = group["probability_of_improvement"]["over"]["mr-linear"]
    assert poi["value"] == pytest.approx(0.5) and poi["ci"] == [None, None]
    md = paths["stats.md"].read_text()
    assert "| CUDA | 2 | 0 | 0.45 | - | 0.45 | - |" in md
    assert "mr-linear, cuda: one seed on every success rate task, so no interval" in md
    for name in ("aggregate.png", "improvement.png", "profiles.png"):
        assert paths[name].read_bytes()[:4] == b"\x89PNG", name
    # two seeds: intervals again
    grid2 = {k: [*v, v[0] + 0.1] for k, v in grid.items()}
    s2 = stats.compute(_rows(grid2), ["a", "b"], ["mr-linear", "cuda"], METRIC, reps=REPS)
    lo, hi = s2["aggregate"][0]["methods"]["cuda"]["mean"]["ci"]
    assert lo < hi


RLIABLE_CHECK = textwrap.dedent(
    """
    import json
    import numpy as np
    try:
        from rliable import library, metrics
    except TypeError:  # rliable pins arch<8; arch 7 calls pandas 2's deprecate_kwarg, which pandas 3 changed
        import pandas.util._decorators as d
        old = d.deprecate_kwarg
        d.deprecate_kwarg = lambda name, new=None, *a, **k: old(FutureWarning, name, new, *a, **k)
        from rliable import library, metrics
    from sb3_pref.zoo.stats import stratified_bootstrap

    rng = np.random.RandomState(5)
    x, y = rng.rand(4, 3), rng.rand(4, 3)
    taus = np.linspace(0, 1, 11)
    cases = {
        "iqm_mean": (lambda a: np.array([metrics.aggregate_iqm(a), metrics.aggregate_mean(a)]), (x,)),
        "poi": (lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), (x, y)),
        "profile": (lambda a: library.score_distributions(a, taus), (x,)),
    }
    out = {}
    for name, (func, arrays) in cases.items():
        np.random.seed(3)  # rliable draws from the global random state
        if name == "profile":
            points, cis = library.create_performance_profile({"k": x}, taus, reps=150)
        else:
            points, cis = library.get_interval_estimates({"k": arrays if len(arrays) > 1 else x}, func, reps=150)
        mine = stratified_bootstrap(func, arrays, 150, seed=3)
        out[name] = [np.asarray(points["k"]).tolist(), np.asarray(cis["k"]).tolist(), mine[0].tolist(), mine[1].tolist()]
    print(json.dumps(out))
    """
)


@needs_rliable
def test_the_bootstrap_gives_rliables_numbers():
    """stratified_bootstrap == rliable.library.get_interval_estimates / create_performance_profile, draw for draw
    (in a subprocess: where arch does not import under pandas 3, it patches pandas there for the comparison)."""
    if __import__("importlib").util.find_spec("arch") is None:
        pytest.skip("rliable.library needs arch")
    done = subprocess.run([sys.executable, "-c", RLIABLE_CHECK], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    for name, (points, cis, my_points, my_cis) in json.loads(done.stdout).items():
        np.testing.assert_array_equal(np.ravel(points), my_points, err_msg=name)
        np.testing.assert_array_equal(cis, my_cis, err_msg=name)


@needs_rliable
def test_stats_leave_out_a_method_without_a_complete_seed_and_group_by_metric():
    grid = {("a", "cuda"): [0.5, None], ("b", "cuda"): [None, 0.5], ("a", "mr-linear"): [0.1, 0.2],
            ("b", "mr-linear"): [0.3, 0.2]}  # fmt: skip
    rows = _rows(grid) + _rows({("walker", "cuda"): [400.0, 500.0], ("walker", "mr-linear"): [300.0, 200.0]}, "mean_return")
    metric = {"a": "success_rate", "b": "success_rate", "walker": "mean_return"}
    s = stats.compute(rows, ["a", "b", "walker"], ["mr-linear", "cuda"], metric, reps=50)
    succ, ret = s["aggregate"]
    assert succ["envs"] == ["a", "b"] and ret["envs"] == ["walker"] and ret["metric"] == "mean_return"
    assert "cuda" in succ["excluded"] and list(succ["methods"]) == ["mr-linear"]
    assert not succ["probability_of_improvement"]["over"]
    assert ret["probability_of_improvement"]["over"]["mr-linear"]["value"] == 1.0
    assert ret["profiles"]["tau"][-1] == 500.0
    assert s["per_task"]["walker"]["paired"]["cuda"]["mean"] == pytest.approx(200.0)
    assert s["per_task"]["a"]["paired"]["cuda"]["n"] == 1 and s["per_task"]["a"]["paired"]["cuda"]["ci"] == [None, None]
    md = stats.to_markdown(s)
    assert "cuda: left out of the success rate aggregate, no seed finished on every task (a: [0], b: [1])" in md
    assert "+0.40 - (n=1)" in md
    with pytest.raises(ValueError, match="repetitions"):
        stats.compute(rows, ["a"], ["cuda"], metric, reps=0)


@needs_rliable
def test_write_outputs_writes_the_statistics(tmp_path):
    rows = _rows(GRID)
    methods = ["gt", "mr-linear", "cuda"]
    paths = bench.write_outputs(tmp_path, rows, ["a", "b"], methods, bootstrap_reps=REPS)
    for name in stats.FILES:
        assert paths[name] == tmp_path / name and paths[name].stat().st_size > 0
    for name in ("aggregate.png", "improvement.png", "profiles.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:4] == b"\x89PNG" and len(data) < 200_000
    assert "curves.png" not in paths and not (tmp_path / "curves.png").exists()  # no run has a learning curve
    first = {n: (tmp_path / n).read_bytes() for n in ("stats.json", "stats.md")}
    bench.write_outputs(tmp_path, rows, ["a", "b"], methods, bootstrap_reps=REPS)
    assert {n: (tmp_path / n).read_bytes() for n in first} == first
    saved = json.loads((tmp_path / "stats.json").read_text())
    assert saved["bootstrap"]["reps"] == REPS and saved["bootstrap"]["seed"] == stats.BOOTSTRAP_SEED
    # no CUDA: no probability of improvement, no improvement.png
    paths = bench.write_outputs(tmp_path / "nocuda", [r for r in rows if r["method"] != "cuda"], ["a", "b"],
                                ["gt", "mr-linear"], bootstrap_reps=20)  # fmt: skip
    assert "improvement.png" not in paths and not (tmp_path / "nocuda" / "improvement.png").exists()


@needs_rliable
def test_aggregate_the_committed_results_csv(tmp_path, capsys):
    """--results CSV: the committed grid, aggregated without its runs; results.csv comes back byte for byte."""
    committed = ROOT / "docs" / "benchmark" / "results.csv"
    out = tmp_path / "agg"
    argv = ["--envs", "box-close", "button-press-topdown", "dial-turn", "--methods", "mr-linear", "cuda", "confidence",
            "gt", "--seeds", "0", "1", "2", "--out", str(out), "--results", str(committed),
            "--bootstrap-reps", "100"]  # fmt: skip
    assert bench_main(argv) == 0
    assert "36 rows of" in capsys.readouterr().out
    assert (out / "results.csv").read_bytes() == committed.read_bytes()
    assert (out / "table.md").read_text() == (ROOT / "docs" / "benchmark" / "table.md").read_text()
    assert not (out / "curves.png").exists() and (out / "bars.png").exists()
    s = json.loads((out / "stats.json").read_text())
    assert s["bootstrap"]["reps"] == 100 and not s["notes"]
    assert s["aggregate"][0]["methods"]["cuda"]["mean"]["value"] == pytest.approx(0.8 / 3, abs=1e-9)
    assert bench_main([*argv[:-2], "--bootstrap-reps", "0"]) == 2
    assert bench_main([*argv[:-4], "--results", str(tmp_path / "none.csv")]) == 2
    assert "no such file" in capsys.readouterr().err


@needs_rliable
def test_plot_benchmark_stats_match_the_benchmarks(tmp_path, capsys):
    """benchmarks/analysis/plot_benchmark.py --stats writes the statistics zoo/benchmark.py --results does, byte for byte."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("plot_benchmark_stats", ROOT / "benchmarks" / "analysis" / "plot_benchmark.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    folder = tmp_path / "bench"
    folder.mkdir()
    shutil.copy(ROOT / "docs" / "benchmark" / "results.csv", folder)
    assert script.main(["--dir", str(folder), "--stats", "--bootstrap-reps", "50"]) == 0
    assert "(50 bootstrap repetitions)" in capsys.readouterr().out
    out = tmp_path / "agg"
    assert bench_main(["--envs", "box-close", "button-press-topdown", "dial-turn", "--methods", "mr-linear", "cuda",
                       "confidence", "gt", "--out", str(out), "--results", str(folder / "results.csv"),
                       "--bootstrap-reps", "50"]) == 0  # fmt: skip
    for name in stats.FILES:
        assert (folder / name).read_bytes() == (out / name).read_bytes(), name


def test_paper_md_puts_our_runs_next_to_the_papers_tables():
    from sb3_pref.zoo import paper
    from sb3_pref.zoo.benchmark import LABELS

    keys = ("env", "method", "seed", "success_rate", "agreement", "kl", "reward_pearson")
    rows = [dict(zip(keys, values, strict=True)) for values in [
        ("box-close", "cuda", 0, 0.5, 0.9, 0.02, 0.8),
        ("box-close", "cuda", 1, 0.7, 0.8, 0.04, 0.6),
        ("dial-turn", "cuda", 0, 0.1, None, None, None),
        ("box-close", "gt", 0, 0.25, None, None, None),
        ("walker-walk", "cuda", 0, None, 0.9, 0.1, 0.5),
    ]]  # fmt: skip
    text = paper.to_markdown(rows, ["box-close", "dial-turn", "walker-walk"], ["gt", "cuda", "confidence"], LABELS)
    lines = text.splitlines()
    assert "| method |  | box-close | dial-turn | avg |" in lines  # walker-walk is not one of the paper's tasks
    # Table 2: our mean ± sample std (ddof=1; no spread for one run), then the paper's row with its average over the same tasks
    i = lines.index("| CUDA | ours | 0.60 ± 0.14 (n=2) | 0.10 (n=1) | 0.35 |")
    assert lines[i + 1] == "|  | paper | 0.64 ± 0.23 | 0.90 ± 0.06 | 0.77 |"
    assert "| Ground Truth | ours | 0.25 (n=1) | - | - |" in lines  # no dial-turn run: no average
    # Tables 8 and 10: a method without runs still shows the paper's row
    assert "| CUDA | ours | 0.0300 (n=2) | - | - |" in lines
    assert "|  | paper (BS+UF) | 0.0124 | 0.0138 | 0.0131 |" in lines
    assert "| Confidence (SURF offline) | paper (CS) | 0.9853 | 0.9621 | 0.9737 |" in lines
    assert "| CUDA | ours | 0.8500 (n=2) | - | - |" in lines
    # Table 12: ours per task, the paper's box-close values in the note
    assert "| CUDA | ours | 0.70 ± 0.14 (n=2) | - |" in lines
    assert "500 labels 0.75" in text and "10,000 labels 0.95" in text
    assert paper.paper_value(paper.TABLE2, "lire", "lever-pull") == (0.82, 0.28)
    assert paper.paper_value(paper.TABLE2, "cuda", "walker-walk") is None
    # Table 3: DMControl returns, ours from mean_return
    assert "## Return on DMControl (Table 3)" in lines
    assert paper.paper_value(paper.TABLE3, "cuda", "walker-walk") == (784.64, 34.21)


def test_paper_md_table3_alone():
    from sb3_pref.zoo import paper

    rows = [{"env": "walker-walk", "method": m, "seed": s, "mean_return": r}
            for m, s, r in (("cuda", 0, 700.0), ("cuda", 1, 800.0), ("gt", 0, 900.0))]  # fmt: skip
    text = paper.to_markdown(rows, ["walker-walk"], ["gt", "mr-linear", "cuda"], {"gt": "GT", "cuda": "CUDA"})
    lines = text.splitlines()
    assert lines[lines.index("| CUDA | ours | 750.0 ± 70.7 (n=2) |") + 1] == "|  | paper | 784.6 ± 34.2 |"
    assert "| mr-linear | paper | 635.0 ± 94.3 |" in lines and "## Success rate (Table 2)" not in text
    assert len(paper.TASKS) == 8 and all(len(v) == 8 for t in (paper.TABLE2, paper.TABLE8, paper.TABLE10) for v in t.values())


def test_the_transcribed_paper_tables_reproduce_the_papers_averages():
    """The paper's avg columns, against the means of the transcribed rows (a typo in a cell moves its row's mean)."""
    from sb3_pref.zoo import paper

    avg2 = {"gt": 0.48, "mr-linear": 0.40, "mr-exp": 0.33, "pt": 0.26, "ipl": 0.09, "oprl": 0.42, "dppo": 0.15,
            "random": 0.53, "confidence": 0.36, "seqrank": 0.20, "lire": 0.54, "cuda": 0.56}  # fmt: skip
    # cells are rounded to 0.01, so their mean and the rounded avg can differ by up to 0.01; MR-exp's printed avg
    # (0.33) does not match its own cells (mean 0.3625): the paper's inconsistency, kept as printed
    assert abs(np.mean([m for m, _ in paper.TABLE2["mr-exp"]]) - 0.3625) < 1e-9
    for method, avg in avg2.items():
        if method != "mr-exp":
            assert abs(np.mean([m for m, _ in paper.TABLE2[method]]) - avg) <= 0.01, method
    avg8 = {"confidence": 0.2997, "uncertainty": 0.0414, "bucket_confidence": 0.0234, "cuda": 0.0236}
    avg10 = {"confidence": 0.9830, "uncertainty": 0.9262, "bucket_confidence": 0.9062, "cuda": 0.9064}
    for table, avgs in ((paper.TABLE8, avg8), (paper.TABLE10, avg10)):
        for method, avg in avgs.items():
            assert abs(np.mean(table[method]) - avg) <= 6e-5, method


def test_a_task_without_runs_gets_its_suites_metric_in_the_table():
    """A partial grid: a MetaWorld task with no row yet is headed 'success' (not 'return'), a DMControl one 'return'."""
    rows = _rows({("box-close", "gt"): [0.5]})
    envs = ["box-close", "dial-turn", "walker-walk"]
    head = bench.to_markdown(bench.aggregate(rows, envs, ["gt", "cuda"]), envs).splitlines()[0]
    assert head.startswith("| Method (mean ± sample std over seeds) | box-close (success) | dial-turn (success) "
                           "| walker-walk (return) | avg |")


@needs_rliable
def test_challenger_and_baseline_pick_the_compared_methods(tmp_path, capsys):
    """--challenger / --baseline: P(PT + CUDA > PT) and paired differences to PT, for a grid without CUDA or
    MR-linear rows; a method not in --methods is refused before anything is written."""
    rows = _rows({("button-press-topdown", "pt"): [0.9, 0.4, 0.0], ("button-press-topdown", "pt+cuda"): [0.9, 0.1, 1.0],
                  ("dial-turn", "pt"): [0.0, 0.0, 0.6], ("dial-turn", "pt+cuda"): [0.1, 0.1, 0.7]})  # fmt: skip
    csv = tmp_path / "results.csv"
    pd.DataFrame(rows, columns=bench.RESULT_COLUMNS).to_csv(csv, index=False)
    argv = ["--envs", "button-press-topdown", "dial-turn", "--methods", "pt", "pt+cuda", "--seeds", "0", "1", "2",
            "--results", str(csv), "--bootstrap-reps", str(REPS)]  # fmt: skip
    assert bench_main([*argv, "--out", str(tmp_path / "default")]) == 0
    default = json.loads((tmp_path / "default" / "stats.json").read_text())
    assert default["aggregate"][0]["probability_of_improvement"]["over"] == {}  # no cuda rows
    assert not (tmp_path / "default" / "improvement.png").exists()
    out = tmp_path / "pt"
    assert bench_main([*argv, "--out", str(out), "--challenger", "pt+cuda", "--baseline", "pt"]) == 0
    s = json.loads((out / "stats.json").read_text())
    poi = s["aggregate"][0]["probability_of_improvement"]
    assert poi["of"] == "pt+cuda" and list(poi["over"]) == ["pt"]
    # the same runs as seeds x tasks matrices, seed order kept
    assert poi["over"]["pt"]["value"] == pytest.approx(stats.probability_of_improvement(
        np.array([[0.9, 0.1], [0.1, 0.1], [1.0, 0.7]]), np.array([[0.9, 0.0], [0.4, 0.0], [0.0, 0.6]])))  # fmt: skip
    paired = s["per_task"]["dial-turn"]
    assert paired["vs"] == "pt" and paired["paired"]["pt+cuda"]["mean"] == pytest.approx(0.1)
    assert "## Per task: paired difference to PT" in (out / "stats.md").read_text() and (out / "improvement.png").exists()
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert bench_main([*argv, "--out", str(bad), "--challenger", "cuda"]) == 2
    assert "--challenger 'cuda' is not one of --methods (pt, pt+cuda)" in capsys.readouterr().err and not bad.exists()


@needs_rliable
def test_stats_hold_the_task_level_comparison_of_challenger_and_baseline(tmp_path):
    """stats.json's "task_level" is task_stats.compute_task_level of cuda against mr-linear on the same scores (one
    entry per metric); stats.md shows it under "Tasks as the unit"; no entry when the baseline has no rows."""
    from sb3_pref.zoo import task_stats

    rows = _rows(GRID)
    bench.write_outputs(tmp_path, rows, ["a", "b"], ["gt", "mr-linear", "cuda"], bootstrap_reps=REPS)
    saved = json.loads((tmp_path / "stats.json").read_text())
    want = task_stats.compute_task_level(stats.scores_by_seed(rows, METRIC), ["a", "b"], "cuda", "mr-linear", REPS)
    assert saved["task_level"] == [json.loads(json.dumps({"metric": "success_rate", **want}))]
    level = saved["task_level"][0]  # two tasks: too few for tasks as the unit, and stats.md says so
    assert "wilcoxon" not in level and "mean_difference" not in level
    assert level["note"] == "2 task(s) with runs of both: a comparison with tasks as the unit needs at least 3"
    md = (tmp_path / "stats.md").read_text()
    assert "## Tasks as the unit" in md and "### Success rate: CUDA against MR-linear" in md
    assert "2 task(s) with runs of both: a comparison with tasks as the unit needs at least 3." in md
    assert md.index("## Tasks as the unit") < md.index("## Notes")
    bench.write_outputs(tmp_path / "nob", [r for r in rows if r["method"] != "mr-linear"], ["a", "b"], ["gt", "cuda"],
                        bootstrap_reps=REPS)  # fmt: skip
    assert json.loads((tmp_path / "nob" / "stats.json").read_text())["task_level"] == []
    assert "Tasks as the unit" not in (tmp_path / "nob" / "stats.md").read_text()
