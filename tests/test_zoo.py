"""zoo/train.py (sb3_pref.commands.train, sb3_pref.zoo.experiment), zoo/enjoy.py and zoo/benchmark.py on the tiny point env."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from sb3_pref.commands import main as cli
from sb3_pref.commands import train as train_cmd
from sb3_pref.commands.benchmark import main as bench_main
from sb3_pref.commands.enjoy import main as enjoy_main
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.envs.point import make_point_dataset
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import duration
from sb3_pref.zoo import benchmark, hyperparams, plots, run_folder
from sb3_pref.zoo.config import RunConfig

ZOO = Path(__file__).resolve().parent.parent / "zoo"
RUN_FILES = ("point-reach.zip", "config.yml", "command.txt", "evaluations.npz", "progress.csv", "reward_model.pt",
             "feedback.csv", "augmented_preferences.csv", "diagnostics.json", "summary.json", "heatmap.png")  # fmt: skip


def _load_zoo(name: str):
    """``sb3_pref.zoo.<name>``, the code behind ``zoo/<name>.py`` and ``sb3-pref <name>``."""
    return importlib.import_module(f"sb3_pref.zoo.{name}")


TINY_PARAMS = [
    "feedback.segment_length:10", "score.n_epochs:1", "reward.n_epochs:1", "augmentation.n_pairs:150",
    "augmentation.n_candidates:150", "augmentation.k_max:6", "log_interval:15", "final_eval_episodes:2",
]  # fmt: skip


def tiny_args(dataset: Path, logs: Path, *extra_params: str) -> list[str]:
    return [
        "--env", "point-reach", "--dataset", str(dataset), "-n", "30", "--eval-freq", "15", "--eval-episodes", "1",
        "--n-feedback", "30", "--seed", "0", "-f", str(logs), "--verbose", "0", "-params", *TINY_PARAMS, *extra_params,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def env_dirs(tmp_path_factory, one_thread_module):
    root = tmp_path_factory.mktemp("zoo")
    dataset = make_point_dataset(40, seed=0).save(root / "point.npz")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SB3_PREF_DATA", str(root / "data"))
        yield root, dataset


@pytest.fixture(scope="module")
def first_run(env_dirs):
    root, dataset = env_dirs
    assert train_cmd.main(tiny_args(dataset, root / "logs")) == 0
    return root / "logs" / "iql" / "point-reach_1"


def test_one_progress_bar_style_and_no_wrapping_message(env_dirs, capfd, tmp_path, monkeypatch):
    """-P: the IQL steps get the same tqdm bar as the reward models (not SB3's rich bar), and SB3 does not announce
    a Monitor for the training env, which offline training never steps."""
    _, dataset = env_dirs
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))  # its own cache: the shared one is the first run's
    args = tiny_args(dataset, tmp_path / "logs")
    args[args.index("--verbose") + 1] = "1"
    assert train_cmd.main([*args, "-P"]) == 0
    out, err = capfd.readouterr()
    assert "Wrapping the env" not in out + err
    assert re.search(r"\riql: 100%\|[^\r\n]*\| 30/30 \[[^\r\n]*step/s\]\n", err), err[-2000:]
    assert re.search(r"\rMR-linear x 3: 100%\|[^\r\n]*\| 1/1 \[[^\r\n]*epoch/s", err), err[-2000:]  # same tqdm style
    assert "\u2501" not in out + err  # rich's bar glyph


def test_train_writes_every_file_of_the_run_folder(first_run):
    for name in RUN_FILES:
        assert (first_run / name).is_file() and (first_run / name).stat().st_size > 0, name
    config = yaml.safe_load((first_run / "config.yml").read_text())
    assert config["iql"]["n_timesteps"] == 30 and config["augmentation"]["z"] == 3.1
    assert config["augmentation"]["n_pairs"] == 150 and config["feedback"]["n_feedback"] == 30
    assert "--n-feedback 30" in (first_run / "command.txt").read_text()
    summary = json.loads((first_run / "summary.json").read_text())
    assert 0 <= summary["success_rate"] <= 1 and np.isfinite(summary["mean_return"])
    assert summary["augment"] == "cuda" and summary["reward"] == "mr-linear"
    diagnostics = json.loads((first_run / "diagnostics.json").read_text())
    assert 0.5 < diagnostics["agreement"] <= 1 and diagnostics["kl"] >= 0
    with np.load(first_run / "evaluations.npz") as npz:
        np.testing.assert_array_equal(npz["timesteps"], [15, 30])
    progress = pd.read_csv(first_run / "progress.csv")
    assert progress["train/n_updates"].max() == 30
    labels = PreferenceDataset.load(first_run / "feedback.csv")
    augmented = PreferenceDataset.load(first_run / "augmented_preferences.csv")
    assert len(labels) == 30 and len(augmented) > 0 and set(augmented.source) == {"aug:cuda"}
    reward = RewardEnsemble.load(first_run / "reward_model.pt")
    assert reward.kind == "linear" and reward.n_members_ == 3
    # Table 12's measure: the learned per-step reward of the relabeled dataset against the ground truth
    from sb3_pref.data.dataset import OfflineDataset
    from sb3_pref.envs.make import make_env
    from sb3_pref.envs.wrappers import LearnedRewardWrapper

    data = OfflineDataset.load(first_run.parents[2] / "point.npz")
    learned = LearnedRewardWrapper(make_env("point-reach"), reward, dataset=data).get_dataset()["rewards"]
    expected = np.corrcoef(learned.astype(np.float64), data.rewards.astype(np.float64))[0, 1]
    assert summary["reward_pearson"] == pytest.approx(expected, abs=1e-9)
    assert diagnostics["reward_pearson"] == summary["reward_pearson"]
    assert summary["dataset_fingerprint"] == data.fingerprint()  # which data the run learned from
    from sb3_pref.precision import resolve_precision

    assert summary["precision"] == {"reward": reward.precision_, "policy": resolve_precision("auto", "cpu")}
    assert reward.precision_ == resolve_precision("auto", "cpu")
    assert summary["update"] == {"score": "autograd", "reward": reward.update_} and reward.update_ == "autograd"
    assert summary["gemm"] == {"score": None, "reward": None, "policy": "mkl"}  # what ran: no fused ensemble step


def test_gemm_routes_from_the_command_line_are_what_the_summary_says_ran(env_dirs, tmp_path, monkeypatch):
    """-params iql.gemm / reward.gemm / score.gemm reach the fused fp32 updates, and summary.json names the route
    each one ran on."""
    _, dataset = env_dirs
    monkeypatch.setenv("SB3_PREF_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("SB3_PREF_GEMM", "openblas")  # the config's keys win over the variable
    args = tiny_args(dataset, tmp_path / "logs", "reward.update:fused", "score.update:fused", "reward.gemm:mkl_mm",
                     "score.gemm:mkl_mm", "iql.gemm:mkl_mm")  # fmt: skip
    assert train_cmd.main([*args, "--precision", "fp32"]) == 0
    summary = json.loads((tmp_path / "logs" / "iql" / "point-reach_1" / "summary.json").read_text())
    assert summary["update"] == {"score": "fused", "reward": "fused"}
    assert summary["gemm"] == {"score": "mkl_mm", "reward": "mkl_mm", "policy": "mkl_mm"}


def test_existing_run_is_never_overwritten_and_stages_come_from_the_cache(env_dirs, first_run, capsys):
    root, dataset = env_dirs
    before = {name: (first_run / name).read_bytes() for name in ("summary.json", "diagnostics.json", "point-reach.zip")}
    # `sb3-pref train` (the same code), with the first run's labels given back as a feedback file.
    feedback = ["--feedback-file", str(first_run / "feedback.csv")]
    assert cli.main(["train", *feedback, *tiny_args(dataset, root / "logs")]) == 0
    second = root / "logs" / "iql" / "point-reach_2"
    assert (second / "summary.json").exists()
    assert {name: (first_run / name).read_bytes() for name in before} == before
    assert yaml.safe_load((second / "config.yml").read_text())["feedback_format"] == "native"
    # Same labels (read back from the file), same seed: every stage is a cache hit.
    hits = json.loads((second / "diagnostics.json").read_text())["cache_hits"]
    assert hits == {"score": True, "augment": True, "reward": True}


def test_enjoy_evaluates_a_run(first_run, capsys):
    enjoy = _load_zoo("enjoy")
    assert enjoy_main(["--run", str(first_run), "--n-episodes", "2", "--no-render"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["env"] == "point-reach" and 0 <= out["success_rate"] <= 1 and len(out["episode_lengths"]) == 2
    found = enjoy.find_run(first_run.parent.parent, "iql", "point-reach", exp_id=1)
    assert found == first_run


TIMING_KEYS = ("timings", "total_seconds")  # summary.json keys that measure time, not results


def _results(run: Path) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


def _weights(run: Path) -> dict:
    from sb3_pref import IQL

    model = IQL.load(run / "point-reach.zip", device="cpu")
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_enjoy_with_the_final_evaluation_seeds_reproduces_the_summary(first_run, capsys):
    """The run's final evaluation plays episodes seed + 2000 + i (docs/zoo.md#evaluation): enjoy.py with
    --seed 2000 and the same number of episodes gives the summary's success rate and returns exactly."""
    summary = json.loads((first_run / "summary.json").read_text())
    n = summary["n_eval_episodes"]
    assert summary["seed"] == 0 and n == 2
    capsys.readouterr()
    assert enjoy_main(["--run", str(first_run), "--n-episodes", str(n), "--seed", "2000", "--no-render"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episode_seeds"] == [2000, 2001]
    assert out["success_rate"] == summary["success_rate"]
    assert out["mean_return"] == summary["mean_return"] and out["std_return"] == summary["std_return"]
    # other seeds are other episodes: the comparison above is not vacuous
    assert enjoy_main(["--run", str(first_run), "--n-episodes", str(n), "--seed", "0", "--no-render"]) == 0
    assert json.loads(capsys.readouterr().out)["mean_return"] != summary["mean_return"]


def test_eval_episodes_replays_both_evaluations_of_a_run(first_run, tmp_path, capsys):
    """benchmarks/analysis/eval_success_gap.py replays the final model on the in-training and the final seed sequences:
    the first n episodes reproduce the last in-training evaluation and summary.json; rows of a run are replaced, not added."""
    path = Path(__file__).parents[1] / "benchmarks" / "analysis" / "eval_success_gap.py"
    spec = importlib.util.spec_from_file_location("eval_episodes", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    summary = json.loads((first_run / "summary.json").read_text())
    with np.load(first_run / "evaluations.npz") as npz:
        training_return = float(np.mean(npz["results"][-1]))
    out = tmp_path / "eval_episodes.csv"
    for _ in range(2):
        assert script.main(["--runs", str(first_run), "--episodes", "5", "--results", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table.episodes) == ["training", "final"] and list(table.first_seed) == [1000, 2000]
    assert list(table.n) == [1, summary["n_eval_episodes"]] and list(table.n_replayed) == [5, 5]
    assert table.recorded_matches.all()
    assert table.replayed_return[0] == pytest.approx(training_return, rel=1e-9)
    assert table.replayed_return[1] == pytest.approx(summary["mean_return"], rel=1e-9)
    assert table.replayed_success[1] == summary["success_rate"]
    assert table.all_return[0] != pytest.approx(table.all_return[1])  # two different episode sequences
    capsys.readouterr()
    assert script.main(["--runs", str(tmp_path)]) == 2
    assert capsys.readouterr().err == (
        f"eval_success_gap.py: error: {tmp_path / 'summary.json'}: no such file (not a finished zoo run)\n"
    )


def test_run_config_reads_a_run_and_refuses_code(first_run, tmp_path, capsys):
    """``run_config`` (enjoy, the benchmark scripts) gives config.yml's values back, and never builds a tagged
    object: a config.yml asking for one fails with the file named, before any model is loaded."""
    enjoy = _load_zoo("enjoy")
    config = enjoy.run_config(first_run)
    assert config == yaml.safe_load((first_run / "config.yml").read_text())
    assert config["env"] == "point-reach" and config["iql"]["n_timesteps"] == 30
    run = tmp_path / "run"
    shutil.copytree(first_run, run)
    (run / "config.yml").write_text("env: point-reach\nseed: !!python/object/apply:os.system ['touch pwned']\n")
    assert enjoy_main(["--run", str(run), "--no-render"]) == 2
    assert capsys.readouterr().err == (
        f"zoo/enjoy.py: error: {run / 'config.yml'}: not plain YAML (could not determine a constructor for the tag "
        "'tag:yaml.org,2002:python/object/apply:os.system')\n"
    )
    assert not Path("pwned").exists()
    (run / "config.yml").write_text("- point-reach\n")
    with pytest.raises(ValueError, match=r"config\.yml: not a zoo run's config \(no 'env' key\)$"):
        enjoy.run_config(run)
    (run / "config.yml").unlink()
    with pytest.raises(FileNotFoundError, match=r"is not a zoo run folder \(no config\.yml\)$"):
        enjoy.run_config(run)


def test_the_latest_run_is_the_largest_number(tmp_path, capsys):
    """Run folders _2 and _10: everything that picks "the latest run" compares the numbers, not the names."""
    enjoy, bench = _load_zoo("enjoy"), _load_zoo("benchmark")
    logs = tmp_path / "logs"
    for n in (2, 10, 9):
        (logs / "iql" / f"point-reach_{n}").mkdir(parents=True)
    (logs / "iql" / "point-reach_x").mkdir()  # not a run folder
    assert enjoy.find_run(logs, "iql", "point-reach").name == "point-reach_10"  # --exp-id 0: the latest
    assert enjoy.find_run(logs, "iql", "point-reach", exp_id=2).name == "point-reach_2"
    assert enjoy_main(["--env", "point-reach", "-f", str(logs), "--no-render"]) == 2
    assert "point-reach_10 is not a zoo run folder" in capsys.readouterr().err  # it looked at _10
    assert run_folder.new_run_dir(logs, "iql", "point-reach").name == "point-reach_11"
    # the benchmark's finished run of a job is its latest run with a summary.json
    folder = tmp_path / "bench" / "seed_0"
    for n in (2, 10):
        (folder / "iql" / f"point-reach_{n}").mkdir(parents=True)
        (folder / "iql" / f"point-reach_{n}" / "summary.json").write_text("{}")
    assert bench.Job("point-reach", "gt", 0, folder, ()).finished_run().name == "point-reach_10"


def test_a_run_repeated_with_no_cache_gives_the_same_results_and_weights(env_dirs, first_run, tmp_path):
    """Same seed, --no-cache: every stage is recomputed, and the summary (timings aside), the diagnostics and the
    policy's weights are those of the first run (which computed every stage too, into the cache)."""
    _, dataset = env_dirs
    logs = tmp_path / "logs"
    for _ in range(2):
        assert train_cmd.main([*tiny_args(dataset, logs), "--no-cache"]) == 0
    runs = [logs / "iql" / "point-reach_1", logs / "iql" / "point-reach_2"]
    for run in runs:
        hits = json.loads((run / "diagnostics.json").read_text())["cache_hits"]
        assert hits == {"score": False, "augment": False, "reward": False}
    assert _results(runs[0]) == _results(runs[1]) == _results(first_run)
    reference = _weights(first_run)
    for run in runs:
        weights = _weights(run)
        assert weights.keys() == reference.keys()
        assert [k for k in reference if not weights[k].equal(reference[k])] == []
    for name in ("feedback.csv", "augmented_preferences.csv"):
        assert (runs[0] / name).read_bytes() == (runs[1] / name).read_bytes() == (first_run / name).read_bytes()
    # another seed is another run
    assert train_cmd.main([*tiny_args(dataset, logs), "--no-cache", "--seed", "1"]) == 0
    other = _weights(logs / "iql" / "point-reach_3")
    assert any(not other[k].equal(reference[k]) for k in reference if k not in ("obs_mean", "obs_std"))


def test_half_written_cache_entries_are_recomputed_by_the_next_run(env_dirs, first_run, tmp_path, monkeypatch):
    """A copy of the first run's cache, damaged as a killed or out-of-space run leaves it: the score model's .pt
    truncated (its .json card present) and the augmentation's folder without diagnostics.json (refined.csv
    present). The next run recomputes both (with a warning for the damaged file), reuses the intact reward entry,
    repairs the cache and ends with the first run's results."""
    root, dataset = env_dirs
    cache = tmp_path / "data"
    shutil.copytree(root / "data", cache)
    monkeypatch.setenv("SB3_PREF_DATA", str(cache))
    keys = json.loads((first_run / "diagnostics.json").read_text())["cache_keys"]
    score = cache / "cache" / "score" / f"{keys['score']}.pt"
    augment = cache / "cache" / "augment" / keys["augment"]
    assert score.with_suffix(".json").exists() and (augment / "refined.csv").exists()
    whole = score.read_bytes()
    score.write_bytes(whole[: len(whole) // 2])
    (augment / "diagnostics.json").unlink()
    with pytest.warns(UserWarning, match=r"damaged cache entry: .*\.pt does not match its checksum; recomputing it"):
        assert train_cmd.main(tiny_args(dataset, tmp_path / "logs")) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    diagnostics = json.loads((run / "diagnostics.json").read_text())
    assert diagnostics["cache_hits"] == {"score": False, "augment": False, "reward": True}
    assert diagnostics["cache_keys"] == keys
    assert _results(run) == _results(first_run)
    assert score.read_bytes() == whole and (augment / "diagnostics.json").exists()  # the entries are whole again
    assert train_cmd.main(tiny_args(dataset, tmp_path / "logs")) == 0
    hits = json.loads((tmp_path / "logs" / "iql" / "point-reach_2" / "diagnostics.json").read_text())["cache_hits"]
    assert hits == {"score": True, "augment": True, "reward": True}


@pytest.mark.parametrize("algo", ["ipl", "dppo"])
def test_reward_free_algorithm_takes_the_preferences(env_dirs, tmp_path, capsys, algo):
    _, dataset = env_dirs
    extra = ["dppo.predictor_epochs:2"] if algo == "dppo" else []
    args = tiny_args(dataset, tmp_path / "logs", *extra)
    args[args.index("-n") + 1] = "10"
    assert train_cmd.main(["--algo", algo, "--augment", "none", *args]) == 0
    run = tmp_path / "logs" / algo / "point-reach_1"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["algo"] == algo and summary["reward"] is None and summary["n_timesteps"] == 10
    assert (run / "point-reach.zip").exists() and not (run / "reward_model.pt").exists()
    assert len(PreferenceDataset.load(run / "feedback.csv")) == 30
    assert train_cmd.main(["--algo", algo, "--reward", "mr-linear", *args]) == 2
    assert f"--algo {algo} learns from the preferences directly; --reward does not apply" in capsys.readouterr().err


def test_query_oprl_spends_the_budget_on_oprl_pairs(env_dirs, first_run, tmp_path):
    from sb3_pref.data.dataset import OfflineDataset
    from sb3_pref.data.teacher import ScriptedTeacher

    _, dataset = env_dirs
    assert train_cmd.main(["--query", "oprl", *tiny_args(dataset, tmp_path / "logs", "feedback.oprl.n_rounds:3")]) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    ds = OfflineDataset.load(dataset)
    labels = PreferenceDataset.load(run / "feedback.csv", ds)
    # The budget (--n-feedback 30), chosen by OPRL in 3 rounds and labeled by the scripted teacher.
    assert len(labels) == 30 and set(labels.source) == {"oprl"}
    np.testing.assert_array_equal(labels.mu, ScriptedTeacher(segment_length=10).label(ds, labels).mu)
    random_labels = PreferenceDataset.load(first_run / "feedback.csv")
    assert not np.array_equal(labels.start_1, random_labels.start_1)
    diagnostics = json.loads((run / "diagnostics.json").read_text())
    assert diagnostics["query"] == "oprl" and diagnostics["oprl"]["pairs_per_round"] == [10, 10, 10]
    assert diagnostics["cache_hits"]["labels"] is False
    # Everything after the labels is unchanged: CUDA on top (the default), 3 x MR-linear, IQL.
    summary = json.loads((run / "summary.json").read_text())
    assert summary["query"] == "oprl" and summary["augment"] == "cuda" and summary["reward"] == "mr-linear"
    assert set(PreferenceDataset.load(run / "augmented_preferences.csv").source) == {"aug:cuda"}
    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["feedback"]["query"] == "oprl" and config["feedback"]["oprl"]["n_rounds"] == 3


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--feedback-file", "FEEDBACK"],
         r"--query oprl selects its own pairs and has the scripted teacher label them; it cannot use --feedback-file"),
        (["--augment", "lire"],
         r"feedback\.query oprl cannot be combined with augmentation\.method lire, which spends the label budget itself"),
        (["-params", "feedback.oprl.n_round:3"], r"unknown hyperparameter feedback\.oprl\.n_round; did you mean 'n_rounds'\?"),
        (["-params", "feedback.oprl.n_rounds:31"], r"feedback\.oprl: n_rounds \(31\) cannot exceed n_feedback \(30\)"),
        (["-params", "feedback.oprl.ensemble_kwargs:{n_epoch: 2}"],
         r"unknown hyperparameter feedback\.oprl\.ensemble_kwargs\.n_epoch; did you mean 'n_epochs'\?"),
    ],
)  # fmt: skip
def test_query_oprl_bad_input_is_refused_before_any_work(env_dirs, first_run, tmp_path, capsys, extra, message):
    import re

    _, dataset = env_dirs
    extra = [str(first_run / "feedback.csv") if e == "FEEDBACK" else e for e in extra]
    args = tiny_args(dataset, tmp_path / "logs")
    args = [*args, *extra[1:]] if extra[0] == "-params" else [*extra, *args]  # -params values go after the others
    assert train_cmd.main(["--query", "oprl", *args]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert not (tmp_path / "logs").exists()


def test_disjoint_seed_scheme_evaluates_the_seeds_block_and_records_it(env_dirs, first_run, tmp_path, capsys):
    """eval.seed_scheme disjoint: run seed 1 plays its final episodes from 1 * 100000 + 2000 (enjoy.py with that seed
    reproduces the summary), its in-training ones from 101000; summary.json names the scheme, the first final seed
    and the pair set's seed (feedback.seed, 0 whatever the run seed)."""
    _, dataset = env_dirs
    args = tiny_args(dataset, tmp_path / "logs", "eval.seed_scheme:disjoint")
    args[args.index("--seed") + 1] = "1"
    assert train_cmd.main(args) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["eval_seed_scheme"], summary["final_eval_seed"], summary["feedback_seed"]) == ("disjoint", 102000, 0)
    assert yaml.safe_load((run / "config.yml").read_text())["eval"]["seed_scheme"] == "disjoint"
    first = json.loads((first_run / "summary.json").read_text())
    assert (first["eval_seed_scheme"], first["final_eval_seed"]) == ("shifted", 2000)
    capsys.readouterr()
    n = str(summary["n_eval_episodes"])
    assert enjoy_main(["--run", str(run), "--n-episodes", n, "--seed", "102000", "--no-render"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episode_seeds"] == [102000, 102001] and out["mean_return"] == summary["mean_return"]
    assert enjoy_main(["--run", str(run), "--n-episodes", n, "--seed", "2001", "--no-render"]) == 0  # shifted's
    assert json.loads(capsys.readouterr().out)["mean_return"] != summary["mean_return"]


def test_one_conf_file_serves_every_algorithm(tmp_path):
    grid = ZOO / "hyperparams" / "cpu_grid.yml"
    steps = {}
    for algo in ("iql", "ipl", "dppo"):
        args = train_cmd.build_parser().parse_args(["--algo", algo, "--env", "box-close", "-conf", str(grid)])
        config, _ = hyperparams.resolve_config(args)
        resolved = config.to_dict()
        steps[algo] = resolved[algo]["n_timesteps"]
        assert resolved["eval"] == {"eval_freq": 5000, "eval_episodes": 10, "final_eval_episodes": 10, "n_eval_envs": "auto",
                                   "overlap": "auto", "seed_scheme": "shifted"}
        assert not set(resolved) & (set(hyperparams.ALGOS) - {algo})  # the other algorithms' sections are dropped
    assert steps == {"iql": 10000, "ipl": 10000, "dppo": 10000}
    # The IQL-only file does not silently give IPL the paper's 300k steps.
    iql_only = str(ZOO / "hyperparams" / "iql_cpu_grid.yml")
    args = train_cmd.build_parser().parse_args(["--algo", "ipl", "--env", "box-close", "-conf", iql_only])
    with pytest.raises(hyperparams.ConfigError, match=r"iql_cpu_grid\.yml: sets iql but has no 'ipl' section"):
        hyperparams.resolve_config(args)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"--env": "point-rech"}, r"error: field 'env': unknown environment 'point-rech'; closest known names: point-reach"),
        ({"--algo": "sac"}, r"unknown algorithm 'sac'; choose one of iql, ipl, dppo"),
        ({"params": "augmentation.zz:2"}, r"unknown hyperparameter augmentation\.zz; did you mean 'z'\?"),
        ({"params": "n_timestep:5"}, r"unknown hyperparameter 'n_timestep'; did you mean 'n_timesteps'\?"),
        ({"params": "reward.n_epoch:5"}, r"unknown hyperparameter reward\.n_epoch; did you mean 'n_epochs'\?"),
        ({"feedback": True}, r"bad\.csv: field 'episode_1': pair 0: episode 999 is out of range \[0, 40\)"),
    ],
)
def test_bad_input_stops_before_any_long_work(env_dirs, tmp_path, capsys, change, message):
    import re

    _, dataset = env_dirs
    args = tiny_args(dataset, tmp_path / "logs")
    for flag in ("--env", "--algo"):
        if flag in change:
            if flag in args:
                args[args.index(flag) + 1] = change[flag]
            else:
                args = [flag, change[flag], *args]
    if "params" in change:
        args.append(change["params"])
    if "feedback" in change:
        frame = pd.DataFrame({"episode_1": [999], "start_1": [0], "length_1": [10], "episode_2": [1], "start_2": [0],
                              "length_2": [10], "mu": [1.0], "source": ["human"]})  # fmt: skip
        frame.to_csv(tmp_path / "bad.csv", index=False)
        args = ["--feedback-file", str(tmp_path / "bad.csv"), *args]
    assert train_cmd.main(args) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert not (tmp_path / "logs").exists()  # no run folder, so no stage ran


def test_benchmark_aggregates_finished_runs_and_resumes(env_dirs, first_run, tmp_path, capsys):
    out = tmp_path / "bench"
    # Finished runs copied from a real tiny run, with known final figures.
    figures = {("cuda", 0): (0.2, 0.9, 0.1), ("cuda", 1): (0.6, 0.8, 0.3), ("mr-linear", 0): (0.5, None, None)}
    for (method, seed), (success, agreement, kl) in figures.items():
        run = out / "runs" / "point-reach" / method / f"seed_{seed}" / "iql" / "point-reach_1"
        shutil.copytree(first_run, run)
        summary = json.loads((run / "summary.json").read_text())
        summary.update(success_rate=success, agreement=agreement, kl=kl)
        (run / "summary.json").write_text(json.dumps(summary))
    argv = ["--envs", "point-reach", "--methods", "mr-linear", "cuda", "--seeds", "0", "1", "--out", str(out)]
    assert bench_main([*argv, "--aggregate-only"]) == 0
    table = (out / "table.md").read_text()
    assert "| CUDA | 0.40 ± 0.28 (n=2) | 0.40 | 0.85 | 0.200 |" in table  # sample std of 0.2, 0.6
    assert "| MR-linear | 0.50 (n=1) | 0.50 | - | - |" in table  # one seed: no std
    results = pd.read_csv(out / "results.csv")
    assert sorted(results["success_rate"]) == [0.2, 0.5, 0.6]
    assert (out / "curves.png").stat().st_size > 0 and (out / "bars.png").stat().st_size > 0
    capsys.readouterr()

    # One real run through the job runner (a zoo/train.py process), then a resume that skips it.
    _, dataset = env_dirs
    train_args = ["--eval-freq", "10", "--eval-episodes", "1", "--n-feedback", "30", "--verbose", "0", "-params", *TINY_PARAMS]
    gt = ["--envs", "point-reach", "--methods", "gt", "--seeds", "0", "--out", str(out), "-n", "20",
          "--dataset-dir", str(dataset.parent), "--train-args", *train_args]  # fmt: skip
    (dataset.parent / "point-reach.npz").write_bytes(dataset.read_bytes())
    assert bench_main(gt) == 0
    log = capsys.readouterr().out
    assert "1 runs: 0 finished before, 1 to run" in log and "gt seed 0: done" in log
    run = out / "runs" / "point-reach" / "gt" / "seed_0" / "iql" / "point-reach_1"
    assert json.loads((run / "summary.json").read_text())["reward"] == "gt"
    assert json.loads((run / "summary.json").read_text())["reward_pearson"] is None  # no learned reward
    assert bench_main(gt) == 0
    assert "1 runs: 1 finished before, 0 to run" in capsys.readouterr().out
    assert bench_main([*gt[: gt.index("--train-args")], "--seeds", "0", "1", "--dry-run"]) == 0
    *lines, estimate = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == ["[done]", "[pending]"] and "--seed 1" in lines[1]
    took = duration(json.loads((run / "summary.json").read_text())["total_seconds"])  # seed 1 at seed 0's time
    assert estimate == f"[benchmark] about {took} left at 1 at a time, at each method's median time over its " \
                       f"finished runs here (gt {took})"
    assert not (run.parent / "point-reach_2").exists()


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures closed during a test (the plotting functions close what they save), in order."""
    import matplotlib.pyplot as plt

    closed = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (closed.append(fig), close(fig)))
    return closed


def test_benchmark_curves_mark_every_evaluation(tmp_path, figures):
    """curves.png: a marker at every evaluation step any seed reached (seeds cut short are not truncated away), the
    mean and std over the seeds that evaluated there, one colour per method in both figures, the final evaluation."""
    bench = _load_zoo("benchmark")
    rows = [
        {"env": "point-reach", "method": "cuda", "seed": 0, "success_rate": 0.5, "mean_return": 1.0, "n_timesteps": 400,
         "curve_steps": [100, 200, 300, 400], "curve_success": [0.0, 0.2, 0.4, 0.6], "curve_return": [1, 2, 3, 4]},
        {"env": "point-reach", "method": "cuda", "seed": 1, "success_rate": 0.7, "mean_return": 2.0, "n_timesteps": 200,
         "curve_steps": [100, 200], "curve_success": [0.2, 0.4], "curve_return": [1, 2]},
        {"env": "point-reach", "method": "gt", "seed": 0, "success_rate": 1.0, "mean_return": 3.0, "n_timesteps": 400,
         "curve_steps": [200, 400], "curve_success": [1.0, 1.0], "curve_return": [5, 6]},
    ]  # fmt: skip
    for row in rows:
        row.update(agreement=None, kl=None)
    methods = ["gt", "cuda"]
    plots._plot_curves(rows, ["point-reach"], methods, tmp_path / "curves.png")
    plots._plot_bars(bench.aggregate(rows, ["point-reach"], methods), ["point-reach"], methods, tmp_path / "bars.png")
    ax = figures[0].axes[0]
    curves = {line.get_label(): line for line in ax.lines if line.get_linestyle() != "None"}
    finals = [line for line in ax.lines if line.get_marker() == "D"]
    cuda = curves["CUDA"]
    assert cuda.get_marker() == "o" and cuda.get_xdata().tolist() == [100, 200, 300, 400]
    np.testing.assert_allclose(cuda.get_ydata(), [0.1, 0.3, 0.4, 0.6])
    assert curves["Ground Truth"].get_xdata().tolist() == [200, 400]
    assert sorted((f.get_xdata()[0], f.get_ydata()[0]) for f in finals) == [(400, 0.6), (400, 1.0)]
    import matplotlib.colors

    assert figures[1].axes[0].get_ylabel() == "final success rate"
    gt_bar = figures[1].axes[0].patches[0].get_facecolor()  # the first method's bar
    assert matplotlib.colors.same_color(gt_bar, curves["Ground Truth"].get_color())
    assert (tmp_path / "curves.png").stat().st_size < 200_000


def test_benchmark_curves_of_one_task_keep_the_whole_legend(tmp_path, figures):
    """One panel is narrower than a legend of four methods: the png still holds all of it (its border is background)."""
    from PIL import Image

    methods = ["gt", "mr-linear", "cuda", "confidence"]
    rows = [{"env": "point-reach", "method": m, "seed": 0, "success_rate": 0.5, "mean_return": 1.0, "n_timesteps": 200,
             "curve_steps": [100, 200], "curve_success": [0.2, 0.5], "curve_return": [1, 2], "agreement": None,
             "kl": None} for m in methods]  # fmt: skip
    plots._plot_curves(rows, ["point-reach"], methods, tmp_path / "curves.png")
    legend = figures[0].legends[0].get_window_extent()
    assert legend.width > figures[0].bbox.width  # the case: a legend wider than the figure
    png = np.asarray(Image.open(tmp_path / "curves.png").convert("L"))
    assert png.shape[1] >= legend.width
    assert png[:, 0].min() == 255 and png[:, -1].min() == 255 and png[-1].min() == 255


def test_benchmark_curves_wrap_into_rows_of_four(tmp_path, figures):
    """Five tasks: two rows of at most four panels, titled in task order, the three unused panels hidden."""
    envs = [f"task-{i}" for i in range(5)]
    rows = [{"env": env, "method": "gt", "seed": 0, "success_rate": 0.5, "mean_return": 1.0, "n_timesteps": 200,
             "curve_steps": [100, 200], "curve_success": [0.2, 0.5], "curve_return": [1, 2], "agreement": None,
             "kl": None} for env in envs]  # fmt: skip
    plots._plot_curves(rows, envs, ["gt"], tmp_path / "curves.png")
    axes = figures[0].axes
    assert len(axes) == 8 and figures[0].get_size_inches().tolist() == [4.2 * 4, 3.4 * 2]
    assert [ax.get_title() for ax in axes if ax.get_visible()] == envs
    assert [ax.get_visible() for ax in axes] == [True] * 5 + [False] * 3
    assert all(len(ax.lines) == 2 for ax in axes[:5])  # the curve and the final diamond on every task


def test_benchmark_reward_quality_plots_each_run(tmp_path, figures):
    """reward_quality.png: one point per run with a learned reward at (reward_pearson, final success), one colour per
    method, GT's mean as a dashed line; not written when no run has a reward_pearson."""
    base = {"mean_return": 1.0, "n_timesteps": 100, "agreement": None, "kl": None}
    rows = [
        {**base, "env": "point-reach", "method": "gt", "seed": 0, "success_rate": 0.9, "reward_pearson": None},
        {**base, "env": "point-reach", "method": "gt", "seed": 1, "success_rate": 0.7, "reward_pearson": float("nan")},
        {**base, "env": "point-reach", "method": "cuda", "seed": 0, "success_rate": 0.6, "reward_pearson": 0.8},
        {**base, "env": "point-reach", "method": "cuda", "seed": 1, "success_rate": 0.4, "reward_pearson": 0.7},
        {**base, "env": "point-reach", "method": "mr-linear", "seed": 0, "success_rate": 0.2, "reward_pearson": 0.5},
    ]
    methods = ["gt", "mr-linear", "cuda"]
    assert plots._plot_reward_quality(rows, ["point-reach"], methods, tmp_path / "rq.png") is True
    ax = figures[0].axes[0]
    points = {line.get_label(): sorted(zip(line.get_xdata(), line.get_ydata(), strict=True)) for line in ax.lines
              if line.get_marker() == "o"}  # fmt: skip
    assert points == {"CUDA": [(0.7, 0.4), (0.8, 0.6)], "MR-linear": [(0.5, 0.2)]}
    dashed = [line for line in ax.lines if line.get_linestyle() == "--"]
    assert len(dashed) == 1 and np.allclose(dashed[0].get_ydata(), 0.8)  # GT's mean success
    assert ax.get_ylim() == (-0.05, 1.05) and (tmp_path / "rq.png").stat().st_size > 0
    no_reward = [{**r, "reward_pearson": None} for r in rows]
    assert plots._plot_reward_quality(no_reward, ["point-reach"], methods, tmp_path / "none.png") is False
    assert not (tmp_path / "none.png").exists()


def test_benchmark_runs_on_a_local_ray(env_dirs, tmp_path, capsys):
    pytest.importorskip("ray", reason="the ray extra is not installed (CI installs it)")
    _, dataset = env_dirs
    (dataset.parent / "point-reach.npz").write_bytes(dataset.read_bytes())
    out = tmp_path / "ray"
    train_args = ["--eval-freq", "10", "--eval-episodes", "1", "--n-feedback", "30", "--verbose", "0", "-params", *TINY_PARAMS]
    argv = ["--envs", "point-reach", "--methods", "gt", "mr-linear", "--seeds", "0", "--out", str(out), "-n", "20",
            "--dataset-dir", str(dataset.parent), "--backend", "ray", "--train-args", *train_args]  # fmt: skip
    assert bench_main(argv) == 0
    log = capsys.readouterr().out
    assert "2 runs: 0 finished before, 2 to run (ray, 1 at a time)" in log
    assert "gt seed 0: done" in log and "mr-linear seed 0: done" in log
    results = pd.read_csv(out / "results.csv")
    assert sorted(results["method"]) == ["gt", "mr-linear"] and (results["n_timesteps"] == 20).all()
    for method in ("gt", "mr-linear"):
        run = out / "runs" / "point-reach" / method / "seed_0" / "iql" / "point-reach_1"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["reward"] == ("gt" if method == "gt" else "mr-linear") and 0.0 <= summary["success_rate"] <= 1.0
    import ray

    assert not ray.is_initialized()  # the benchmark shut down the Ray it started


def test_benchmark_dry_run_lists_the_other_methods_with_their_flags(tmp_path, capsys):
    # Written out here, independently of benchmark.METHODS: method -> the zoo/train.py flags it must pass.
    expected = {
        "ipl": "--algo ipl --augment none", "ipl+cuda": "--algo ipl --augment cuda",
        "dppo": "--algo dppo --augment none", "dppo+cuda": "--algo dppo --augment cuda",
        "pt": "--algo iql --augment none --reward pt", "pt+cuda": "--algo iql --augment cuda --reward pt",
        "mr-exp": "--algo iql --augment none --reward mr-exp", "mr-exp+cuda": "--algo iql --augment cuda --reward mr-exp",
        "oprl": "--algo iql --augment none --reward mr-linear --query oprl",
        "oprl+cuda": "--algo iql --augment cuda --reward mr-linear --query oprl",
        "cuda": "--algo iql --augment cuda --reward mr-linear", "gt": "--algo iql --augment none --reward gt",
    }  # fmt: skip
    argv = ["--envs", "box-close", "dial-turn", "--methods", *expected, "--seeds", "0", "1", "2", "--out", str(tmp_path),
            "--dry-run", "--train-args", "-conf", "zoo/hyperparams/cpu_grid.yml"]  # fmt: skip
    assert bench_main(argv) == 0
    *lines, estimate = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 * 3 * len(expected) and all(line.startswith("[pending]") for line in lines)
    untimed = ", ".join(benchmark.run_order(list(expected)))  # in the order the runs start
    assert estimate == f"[benchmark] no time estimate yet: {untimed} have no finished run here to time"
    for line in lines:
        words = line.split()
        method = Path(words[words.index("-f") + 1]).parent.name
        flags = [f"{w} {words[i + 1]}" for i, w in enumerate(words) if w in ("--algo", "--augment", "--reward", "--query")]
        assert " ".join(flags) == expected[method], line
        assert line.endswith("-conf zoo/hyperparams/cpu_grid.yml")
    assert {Path(line.split()[line.split().index("-f") + 1]).parent.name for line in lines} == set(expected)
    assert not (tmp_path / "runs").exists()  # a dry run starts nothing


def test_benchmark_estimates_the_time_left_from_each_methods_finished_runs(tmp_path, capsys):
    def finish(method, seed, seconds, resumed_at_step=None):
        run = tmp_path / "runs" / "box-close" / method / f"seed_{seed}" / "iql" / "box-close_1"
        run.mkdir(parents=True)
        (run / "summary.json").write_text(json.dumps({"total_seconds": seconds, "resumed_at_step": resumed_at_step}))

    finish("gt", 0, 600.0)
    finish("gt", 1, 10.0, resumed_at_step=40000)  # times its last process only: not a run's time
    finish("cuda", 0, 1200.0)
    finish("cuda", 1, 1800.0)
    argv = ["--envs", "box-close", "--methods", "gt", "cuda", "--seeds", "0", "1", "2", "--out", str(tmp_path),
            "--dry-run", "--n-jobs", "2"]  # fmt: skip
    assert bench_main(argv) == 0
    *lines, estimate = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == ["[done]", "[done]", "[done]", "[done]", "[pending]", "[pending]"]
    # pending: gt seed 2 at gt's 600 s and cuda seed 2 at cuda's median 1,500 s, two at a time
    assert estimate == ("[benchmark] about 17.5 min left at 2 at a time, at each method's median time over its "
                        "finished runs here (gt 10.0 min, cuda 25.0 min)")  # fmt: skip
    assert bench_main([*argv[:5], "mr-linear", *argv[5:]]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == (
        "[benchmark] no time estimate yet: mr-linear has no finished run here to time")
    finish("gt", 2, 600.0)
    finish("cuda", 2, 600.0)
    assert bench_main(argv) == 0  # nothing pending: no estimate line
    assert all(line.startswith("[done]") for line in capsys.readouterr().out.splitlines())


def test_benchmark_runs_the_first_score_ensemble_user_first_and_the_others_last(tmp_path, capsys):
    argv = ["--envs", "box-close", "dial-turn", "--methods", "gt", "mr-linear", "confidence", "cuda", "--seeds", "0",
            "1", "--out", str(tmp_path), "--dry-run"]  # fmt: skip
    assert bench_main(argv) == 0
    *lines, _ = capsys.readouterr().out.splitlines()
    runs = [Path(line.split()[line.split().index("-f") + 1]).parts[-3:] for line in lines]
    # seed-major, then task; within a task and seed, CUDA runs after confidence has trained the shared score models
    order = ("confidence", "gt", "mr-linear", "cuda")
    assert runs == [(env, m, f"seed_{s}") for s in (0, 1) for env in ("box-close", "dial-turn") for m in order]
    assert benchmark.run_order(["gt", "cuda", "mr-linear"]) == ["gt", "cuda", "mr-linear"]  # one user: as given
    assert benchmark.run_order(["cuda", "ipl", "lire+cuda"]) == ["cuda", "ipl", "lire+cuda"]


def test_benchmark_bad_input(tmp_path, capsys):
    assert bench_main(["--envs", "point-reach", "--methods", "cudaa", "--out", str(tmp_path)]) == 2
    assert "unknown method 'cudaa' (did you mean 'cuda'?)" in capsys.readouterr().err
    assert bench_main(["--envs", "point-reach", "--out", str(tmp_path), "--threads", "0"]) == 2
    assert "--threads must be >= 1, got 0" in capsys.readouterr().err
    if importlib.util.find_spec("ray") is None:
        assert bench_main(["--envs", "point-reach", "--methods", "gt", "--out", str(tmp_path), "--backend", "ray"]) == 2
        assert "--backend ray needs Ray: pip install 'sb3-pref[ray]'" in capsys.readouterr().err


def test_hyperparams_file_covers_the_papers_tasks():
    table = yaml.safe_load((ZOO / "hyperparams" / "iql.yml").read_text())
    tasks = ["box-close", "button-press-topdown", "button-press-topdown-wall", "dial-turn", "sweep", "sweep-into",
             "drawer-open", "lever-pull", "hopper-hop", "walker-walk", "humanoid-walk"]  # fmt: skip
    assert set(tasks) | {"default", "point-reach"} == set(table)
    default = table["default"]
    assert default["iql"]["n_timesteps"] == 300_000 and default["feedback"]["n_feedback"] == 500
    assert default["augmentation"]["n_pairs"] == 10_000 and default["augmentation"]["z"] == 3.1
    assert default["score"]["n_members"] == 7 and default["reward"]["n_members"] == 3
    for algo in hyperparams.ALGOS:
        for task in tasks:
            config, _ = hyperparams.load_hyperparams(algo, task)
            run = RunConfig.from_dict(algo, task, config).validate()  # every key is a real constructor argument or ours
            assert all(k.startswith("augmentation.") for k in run.ignored), run.ignored  # only other methods' keys


def test_hyperparameter_resolution_order(tmp_path):
    conf = tmp_path / "conf.yml"
    conf.write_text("default:\n  augmentation: {z: 2.0}\nbox-close:\n  augmentation: {k_max: 12}\n")
    parser = train_cmd.build_parser()
    args = parser.parse_args(
        ["--env", "box-close-v3", "-conf", str(conf), "-n", "77", "--augment", "confidence",
         "-params", "augmentation.k_max:14", "policy_kwargs:dict(net_arch=[64, 64])", "reward.normalize:minmax"]
    )  # fmt: skip
    run, origin = hyperparams.resolve_config(args)
    assert origin == f"iql.yml:box-close-v3 + {conf}"
    aug = run.pipeline.augmentation
    assert aug.method == "confidence" and aug.kwargs == {"n_pairs": 10000, "n_candidates": 10000, "z": 2.0, "k_max": 14}
    # z and k_max are CUDA's: confidence does not take them, and config.yml says so
    why = "not an argument of confidence"
    assert run.ignored == {"augmentation.z": why, "augmentation.k_max": why}
    assert run.to_dict()["augmentation"]["tau"] == 0.999  # the resolved config holds the method's defaults
    assert run.algo.n_timesteps == 77 and run.pipeline.reward.normalize == "minmax"
    assert hyperparams.eval_policy_kwargs(run.algo.policy_kwargs) == {"net_arch": [64, 64]}
    config = run.to_dict()
    parse = hyperparams.parse_value
    assert parse("1e-3") == 1e-3 and parse("null") is None and parse("[1, 2]") == [1, 2]
    # As in rl-zoo, a bare key the algorithm has is the algorithm's; one only the models share is ambiguous.
    bare = hyperparams.apply_overrides(config, ["batch_size:64", "learning_rate:1e-3"])
    assert bare["iql"]["batch_size"] == 64 and bare["iql"]["learning_rate"] == 1e-3
    assert bare["score"]["batch_size"] == config["score"]["batch_size"] == 32
    several = r"hyperparameter 'n_members' is in several sections \['score', 'reward'\]"
    with pytest.raises(hyperparams.ConfigError, match=several):
        hyperparams.apply_overrides(config, ["n_members:5"])
    with pytest.raises(
        hyperparams.ConfigError, match=r"unknown hyperparameter section 'augmentaton' in 'augmentaton\.z:1'; did you mean"
    ):
        hyperparams.apply_overrides(config, ["augmentaton.z:1"])


# ---------------------------------------------------------------------------------------------- resuming
class _Killed(RuntimeError):
    """Stands for the end of a session: training stops in the middle of an evaluation."""


def _kill_at(step: int):
    def after_eval(num_timesteps, scores):
        if num_timesteps == step:
            raise _Killed(f"killed at step {num_timesteps}")

    return after_eval


def _mark_killed(run: Path) -> None:
    """Make ``run`` look like a SIGKILL'd run: running.json of a dead process, no failed.json."""
    import socket
    import subprocess

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run / "failed.json").unlink()
    (run / "running.json").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    assert run_folder.run_state(run) == "incomplete"


RESUME_PARAMS = ["-n", "45", "--eval-freq", "15"]  # resume points at 15 and 30; log lines every 10 steps


def _resume_args(dataset: Path, logs: Path) -> list[str]:
    return [*tiny_args(dataset, logs, "log_interval:10"), *RESUME_PARAMS]


@pytest.fixture(scope="module")
def killed_and_whole(env_dirs):
    """The same run twice: once uninterrupted, once killed in its second evaluation (step 30, before the resume
    point of that step; the last point is step 15's, in the middle of a log window) and resumed with ``--resume``."""
    root, dataset = env_dirs
    assert train_cmd.main(_resume_args(dataset, root / "whole")) == 0
    argv = _resume_args(dataset, root / "killed")
    args = train_cmd.build_parser().parse_args(argv)
    args._argv = argv
    with pytest.raises(_Killed):
        train_cmd.run(args, after_eval=_kill_at(30))
    killed = root / "killed" / "iql" / "point-reach_1"
    shutil.copytree(killed, root / "killed-copy")  # as the kill left it, for the benchmark's test
    return root / "whole" / "iql" / "point-reach_1", killed


def test_a_killed_run_writes_its_last_resume_point(killed_and_whole):
    _, killed = killed_and_whole
    point = json.loads((killed / "resume.json").read_text())
    assert point["step"] == 15 and point["state"] == "resume_15.pt" and point["loss_count"] == 5  # steps 11-15
    assert sorted(p.name for p in killed.glob("resume_*")) == ["resume_15.pt"]  # tensors: no pickled SB3 zip
    assert point["attributes"]["num_timesteps"] == point["attributes"]["_n_updates"] == 15 and point["n_timesteps"] == 45
    import torch as th

    state = th.load(killed / "resume_15.pt", weights_only=True)  # tensors and builtin containers only
    assert sorted(state) == ["parameters", "rng"] and sorted(state["parameters"]) == ["policy", "policy.optimizer"]
    assert point["argv"][:2] == ["--env", "point-reach"] and point["cwd"] == os.getcwd()
    with np.load(killed / "evaluations.npz") as npz:
        np.testing.assert_array_equal(npz["timesteps"], [15, 30])  # the evaluation at 30 ran, then the kill


def test_resume_ends_with_the_weights_evaluations_and_log_of_the_uninterrupted_run(killed_and_whole, capsys):
    import torch as th

    from sb3_pref import IQL

    whole, killed = killed_and_whole
    _mark_killed(killed)
    assert cli.main(["train", "--resume", str(killed), "--verbose", "1"]) == 0
    assert f"resuming {killed} at step 15" in capsys.readouterr().out
    assert run_folder.run_state(killed) == "finished"
    assert not (killed / "resume.json").exists() and not list(killed.glob("resume_*.zip"))
    a, b = IQL.load(whole / "point-reach.zip"), IQL.load(killed / "point-reach.zip")
    assert a.num_timesteps == b.num_timesteps == 45
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert [k for k in sa if not th.equal(sa[k], sb[k])] == []
    oa, ob = a.policy.optimizer.state_dict()["state"], b.policy.optimizer.state_dict()["state"]
    assert all(th.equal(oa[i]["exp_avg_sq"], ob[i]["exp_avg_sq"]) for i in oa)
    with np.load(whole / "evaluations.npz") as x, np.load(killed / "evaluations.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key])
            assert x[key].dtype == y[key].dtype
    # progress.csv: the same rows and losses (times differ), the rows before the point kept as they were
    pa, pb = pd.read_csv(whole / "progress.csv"), pd.read_csv(killed / "progress.csv")
    losses = ["time/total_timesteps", "train/n_updates", "train/value_loss", "train/critic_loss", "train/actor_loss",
              "eval/mean_reward", "train/actor_learning_rate"]  # fmt: skip
    pd.testing.assert_frame_equal(pa[losses], pb[losses])
    assert list(pb["time/total_timesteps"]) == [10, 15, 20, 30, 30, 40, 45]
    sa, sb = (json.loads((run / "summary.json").read_text()) for run in (whole, killed))
    assert (sb["success_rate"], sb["mean_return"]) == (sa["success_rate"], sa["mean_return"])
    assert sa["resumed_at_step"] is None and sb["resumed_at_step"] == 15


def test_a_run_started_with_sb3_pref_train_resumes_to_the_uninterrupted_weights(env_dirs, killed_and_whole,
                                                                            tmp_path, monkeypatch, capsys):
    """``sb3-pref train`` stores its own arguments (not ``train ...``), and a flag granting trust is typed again."""
    import functools

    import torch as th

    from sb3_pref import IQL

    _, dataset = env_dirs
    whole, _ = killed_and_whole
    argv = [*_resume_args(dataset, tmp_path), "--trust-pickle"]  # an .npz dataset: the same run as `whole`
    with monkeypatch.context() as mp:  # cli.main calls train_cmd.run(args): kill it in its evaluation at step 30
        mp.setattr(train_cmd, "run", functools.partial(train_cmd.run, after_eval=_kill_at(30)))
        with pytest.raises(_Killed):
            cli.main(["train", *argv])
    run = tmp_path / "iql" / "point-reach_1"
    assert json.loads((run / "resume.json").read_text())["argv"] == argv
    import shlex

    assert (run / "command.txt").read_text() == shlex.join(["sb3-pref", "train", *argv]) + "\n"
    assert train_cmd.main(["--resume", str(run), "--verbose", "0"]) == 2
    assert capsys.readouterr().err == (
        "zoo/train.py: error: the run was started with --trust-pickle; --resume never takes it from resume.json: "
        f"type it again (--resume {run} --trust-pickle)\n"
    )
    assert train_cmd.main(["--resume", str(run), "--verbose", "0", "--trust-pickle"]) == 0
    sa, sb = (IQL.load(r / "point-reach.zip").policy.state_dict() for r in (whole, run))
    assert [k for k in sa if not th.equal(sa[k], sb[k])] == []
    with np.load(whole / "evaluations.npz") as x, np.load(run / "evaluations.npz") as y:
        np.testing.assert_array_equal(x["results"], y["results"])


class _Payload:
    """A pickle whose loading would create ``marker``: resuming must never load it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _snapshot(folder: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file()}  # fmt: skip


def _rehash(run: Path, point: dict) -> None:
    import hashlib

    point["sha256"] = {name: hashlib.sha256((run / name).read_bytes()).hexdigest() for name in point["sha256"]}


def _tamper(case: str, run: Path, point: dict, marker: Path, other_dataset: Path) -> list[str]:
    """Change the copied run folder as ``case`` says; returns the flags typed after ``--resume RUN``."""
    import pickle
    import zipfile

    import torch as th

    if case in ("state-pickle", "state-pickle-rehashed"):
        with open(run / "resume_15.pt", "wb") as fh:
            pickle.dump({"parameters": _Payload(marker)}, fh)
        if case == "state-pickle-rehashed":
            _rehash(run, point)
    elif case == "state-torch-pickle":  # a torch file with an object in it, its hash recorded
        th.save({"parameters": {"policy": {"w": _Payload(marker)}}, "rng": {}}, run / "resume_15.pt")
        _rehash(run, point)
    elif case == "old-zip":  # the format before: an SB3 zip, whose "data" entry SB3's loader would unpickle
        import base64

        blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
        with zipfile.ZipFile(run / "resume_15.zip", "w") as z:
            z.writestr("data", json.dumps({"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": blob}}))
        point.clear()
        point.update({"step": 15, "model": "resume_15.zip", "argv": ["--env", "point-reach"], "cwd": "/",
                      "loss_sums": None, "loss_count": 0, "best_mean_reward": None})  # fmt: skip
    elif case == "garbage-state":
        (run / "resume_15.pt").write_bytes(b"\x00garbage" * 8)
        _rehash(run, point)
    elif case == "wrong-shape":
        state = th.load(run / "resume_15.pt", weights_only=True)
        key = next(iter(state["parameters"]["policy"]))
        state["parameters"]["policy"][key] = th.zeros(3)
        th.save(state, run / "resume_15.pt")
        _rehash(run, point)
    elif case == "config-changed":
        with open(run / "config.yml", "a") as fh:
            fh.write("# edited\n")
    elif case == "lost-state":
        (run / "resume_15.pt").unlink()
    elif case == "trust-pickle":
        point["argv"].append("--trust-pickle")
    elif case == "import":
        point["argv"] += ["--import", "resume_payload"]
    elif case == "other-dataset":
        point["argv"][point["argv"].index("--dataset") + 1] = str(other_dataset)
    elif case == "search":
        point["argv"].append("-optimize")
    elif case == "step-huge":
        point["step"] = 10**30
    elif case == "bad-step":
        point["step"] = -3
    elif case == "n-timesteps":
        point["n_timesteps"] = 100
    elif case == "counter":
        point["attributes"]["_n_updates"] = -1
    elif case == "attribute-method":
        point["attributes"]["learn"] = 1
    elif case == "attribute-type":
        point["attributes"]["batch_size"] = "256"
    elif case == "garbage-progress":
        (run / "progress.csv").write_bytes(b"\xff\xfe" + bytes(range(256)))
    elif case == "progress-columns":
        (run / "progress.csv").write_text("a,b\n1,2\n")
    elif case == "garbage-evaluations":
        (run / "evaluations.npz").write_bytes(b"PK\x03\x04garbage")
    (run / "resume.json").write_text(json.dumps(point))
    return {"retype-missing": [], "extra-trust": ["--trust-pickle"], "extra-import": ["--import", "json"],
            "extra-flag": ["--seed", "3"]}.get(case, [])  # fmt: skip


RUN = "<run>/resume.json: "
RESUME_CASES = [
    ("finished", "the run has finished (summary.json); there is nothing to resume"),
    ("no-point", "has no resume point (resume.json): the run was stopped before its first one"),
    ("missing", "run folder not found (--resume)"),
    ("extra-flag", "--resume continues the run with its own command line; it takes no other flags (--seed)"),
    ("state-pickle", RUN + "field 'sha256': resume_15.pt does not match its recorded sha256: the run folder was "
                     "changed after the point was written; start the run again"),
    ("state-pickle-rehashed", "<run>/resume_15.pt: cannot read the resume point's tensors (UnpicklingError: "),
    ("state-torch-pickle", "<run>/resume_15.pt: cannot read the resume point's tensors (UnpicklingError: Weights "
                           "only load failed"),
    ("garbage-state", "<run>/resume_15.pt: cannot read the resume point's tensors ("),
    ("wrong-shape", "<run>/resume_15.pt: policy."),
    ("old-zip", RUN + "an older resume point (an SB3 zip, which resuming no longer unpickles); start the run again"),
    ("config-changed", RUN + "field 'sha256': config.yml does not match its recorded sha256"),
    ("lost-state", RUN + "field 'sha256': names resume_15.pt, which is not in <run>"),
    ("trust-pickle", "the run was started with --trust-pickle; --resume never takes it from resume.json: type it "
                     "again (--resume <run> --trust-pickle)"),
    ("import", "the run was started with --import resume_payload; --resume never takes it from resume.json: type "
               "it again (--resume <run> --import resume_payload)"),
    ("extra-trust", "the run was started without --trust-pickle; resume it without --trust-pickle"),
    ("extra-import", "the run was started without --import json; resume it without it"),
    ("other-dataset", RUN + "field 'dataset_fingerprint': the run trained on dataset "),
    ("search", "<run>: the run's command line in resume.json is not one run's: "),
    ("step-huge", RUN + f"field 'step': must be an integer in [1, n_timesteps=45], got {10**30}"),
    ("bad-step", RUN + "field 'step': must be an integer in [1, n_timesteps=45], got -3"),
    ("n-timesteps", RUN + "field 'n_timesteps': must be the run's n_timesteps (45), got 100"),
    ("counter", RUN + "field 'attributes._n_updates': must be an integer in [0, step=15], got -1"),
    ("attribute-method", RUN + "field 'attributes.learn': names IQL.learn, which is not a model attribute"),
    ("attribute-type", RUN + "field 'attributes.batch_size': must be like the model's int batch_size, got '256'"),
    ("garbage-progress", "<run>/progress.csv: cannot read the training log (UnicodeDecodeError: "),
    ("progress-columns", "<run>/progress.csv: has no column 'time/total_timesteps'; cannot cut it back to a resume point"),
    ("garbage-evaluations", "<run>/evaluations.npz: cannot read the evaluations ("),
]  # fmt: skip


@pytest.mark.parametrize("case, message", RESUME_CASES, ids=[c[0] for c in RESUME_CASES])
def test_resume_bad_input(env_dirs, first_run, killed_and_whole, tmp_path, capsys, monkeypatch, case, message):
    """A damaged or changed run folder is refused with one line, exit 2, before anything is written: every file
    keeps its bytes and no payload in it runs (``resume_payload`` would create the marker on import)."""
    root, _ = env_dirs
    marker = tmp_path / "PWNED"
    (tmp_path / "resume_payload.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    other = make_point_dataset(40, seed=1).save(tmp_path / "other.npz")
    run = tmp_path / "iql" / "point-reach_1"
    typed: list[str] = []
    if case == "finished":
        shutil.copytree(first_run, run)
    elif case == "no-point":
        shutil.copytree(first_run, run)
        (run / "summary.json").unlink()
        (run / "failed.json").write_text("{}")
    elif case != "missing":
        shutil.copytree(root / "killed-copy", run)  # a real resume point at step 15 (failed.json: stopped)
        point = json.loads((run / "resume.json").read_text())
        typed = _tamper(case, run, point, marker, other)
    before = _snapshot(tmp_path)
    assert train_cmd.main(["--resume", str(run), *typed]) == 2
    err = capsys.readouterr().err
    assert message.replace("<run>", str(run)) in err, err
    assert "Traceback" not in err and err.count("\n") == 1
    after = _snapshot(tmp_path)
    if case in ("wrong-shape", "attribute-method", "attribute-type"):  # found once the model is built,
        # after the stages ran (their timings in diagnostics.json) and with the error it stopped with in failed.json
        changed = {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}
        assert changed == {"iql/point-reach_1/failed.json", "iql/point-reach_1/diagnostics.json"}, changed
        assert message.split(": ")[-1] in json.loads((run / "failed.json").read_text())["error"]
    else:
        assert after == before  # nothing written or changed in the run folder, and no marker
    assert not marker.exists() and "resume_payload" not in sys.modules


@pytest.mark.parametrize("owner", ["[1]", '{"pid": 1e400}', '{"pid": 10000000000000000000000000000000}', '{"pid": 0}',
                                   '{"pid": -1}', '{"pid": "x"}', "{not json"])
def test_a_damaged_running_json_marks_the_run_killed(tmp_path, owner):
    import socket

    (tmp_path / "running.json").write_text(owner.replace("}", f', "host": "{socket.gethostname()}"}}', 1)
                                           if owner.startswith('{"') else owner)  # fmt: skip
    assert run_folder.run_state(tmp_path) == "incomplete"


def test_benchmark_resumes_a_killed_run_from_its_resume_point(env_dirs, killed_and_whole, tmp_path, capsys):
    bench = _load_zoo("benchmark")
    root, dataset = env_dirs
    whole, _ = killed_and_whole
    folder = tmp_path / "runs" / "point-reach" / "cuda" / "seed_0"
    run = folder / "iql" / "point-reach_1"
    shutil.copytree(root / "killed-copy", run)
    point = json.loads((run / "resume.json").read_text())
    point["argv"][point["argv"].index("-f") + 1] = str(folder)
    (run / "resume.json").write_text(json.dumps(point))
    _mark_killed(run)
    job = bench.Job("point-reach", "cuda", 0, folder, tuple(_resume_args(dataset, folder)))
    status = bench.run_job(job)
    assert status["rc"] == 0 and capsys.readouterr().out.startswith(f"[benchmark] {run} was killed; resuming it")
    assert "--resume" in (folder / "train.log").read_text() and not (run.parent / "point-reach_2").exists()
    assert json.loads((run / "summary.json").read_text())["resumed_at_step"] == 15
    with np.load(whole / "evaluations.npz") as x, np.load(run / "evaluations.npz") as y:
        np.testing.assert_array_equal(x["results"], y["results"])


@pytest.mark.parametrize("algo", ["ipl", "dppo"])
def test_reward_free_algorithms_resume_to_the_uninterrupted_weights(env_dirs, tmp_path, algo):
    import torch as th

    from sb3_pref.algos import ALGOS

    _, dataset = env_dirs
    runs = {}
    for name in ("whole", "killed"):
        argv = ["--algo", algo, *_resume_args(dataset, tmp_path / name)]
        args = train_cmd.build_parser().parse_args(argv)
        args._argv = argv
        if name == "whole":
            assert train_cmd.run(args) == 0
        else:
            with pytest.raises(_Killed):
                train_cmd.run(args, after_eval=_kill_at(30))
        runs[name] = tmp_path / name / algo / "point-reach_1"
    assert train_cmd.main(["--resume", str(runs["killed"]), "--verbose", "0"]) == 0
    a, b = (ALGOS[algo].load(runs[name] / "point-reach.zip") for name in ("whole", "killed"))
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert [k for k in sa if not th.equal(sa[k], sb[k])] == []
    with np.load(runs["whole"] / "evaluations.npz") as x, np.load(runs["killed"] / "evaluations.npz") as y:
        np.testing.assert_array_equal(x["results"], y["results"])
        np.testing.assert_array_equal(x["timesteps"], [15, 30, 45])


def test_benchmark_worker_lines_are_single_writes(monkeypatch):
    """A worker thread's message is one write, text and newline together, so two workers' lines cannot run into
    each other (print writes them apart: 18 Dec's queue log had "...seed 1 again[benchmark] ... resuming it")."""
    bench = _load_zoo("benchmark")
    writes = []

    class Out:
        def write(self, text):
            writes.append(text)

        def flush(self):
            pass

    monkeypatch.setattr(bench.sys, "stdout", Out())
    bench._say("[benchmark] a")
    bench._say("[benchmark] b")
    assert writes == ["[benchmark] a\n", "[benchmark] b\n"]


# ---------------------------------------------------------------------- rl-zoo's other train.py flags
@pytest.fixture(scope="module")
def flags_run(env_dirs):
    """One tiny run with --num-threads 1, --log-interval 5, --eval-env-kwargs and -uuid."""
    import torch

    root, dataset = env_dirs
    torch.set_num_threads(2)  # nothing runs before the run sets --num-threads (one_thread_module restores it)
    argv = [*tiny_args(dataset, root / "flag_logs"), "--num-threads", "1", "--log-interval", "5", "-uuid",
            "--eval-env-kwargs", "terminate_on_success:false", "max_episode_steps:7"]  # fmt: skip
    assert train_cmd.main(argv) == 0
    assert torch.get_num_threads() == 1
    (run,) = (root / "flag_logs" / "iql").iterdir()
    return run


def test_num_threads_sets_torch_threads_and_is_recorded(flags_run, first_run):
    import torch

    assert json.loads((flags_run / "summary.json").read_text())["num_threads"] == 1
    assert json.loads((first_run / "summary.json").read_text())["num_threads"] == torch.get_num_threads()


def test_log_interval_sets_the_training_rows(flags_run, first_run):
    def train_rows(run: Path) -> list[int]:
        progress = pd.read_csv(run / "progress.csv")
        return progress["train/n_updates"].dropna().astype(int).tolist()

    assert train_rows(first_run) == [15, 30]  # the yml's log_interval (here -params log_interval:15)
    assert train_rows(flags_run) == [5, 10, 15, 20, 25, 30]
    assert yaml.safe_load((flags_run / "config.yml").read_text())["iql"]["log_interval"] == 5


def test_eval_env_kwargs_reach_the_evaluation_env_only(flags_run, first_run):
    with np.load(flags_run / "evaluations.npz") as npz:
        assert npz["ep_lengths"].ravel().tolist() == [7, 7]  # no termination on success, 7-step time limit
    config = yaml.safe_load((flags_run / "config.yml").read_text())
    assert config["eval_env_kwargs"] == {"terminate_on_success": False, "max_episode_steps": 7}
    assert "env_kwargs" not in config  # the training env is the default one
    with np.load(first_run / "evaluations.npz") as npz:
        assert max(npz["ep_lengths"].ravel()) <= 50


def test_uuid_appends_a_uuid_to_the_run_folder(flags_run):
    import re
    import uuid

    m = re.fullmatch(r"point-reach_1_([0-9a-f-]{36})", flags_run.name)
    assert m is not None and str(uuid.UUID(m.group(1))) == m.group(1)
    assert run_folder.new_run_dir(flags_run.parent.parent, "iql", "point-reach").name == "point-reach_2"


def test_gym_packages_is_import():
    args = train_cmd.build_parser().parse_args(["--gym-packages", "a", "b", "--import", "c"])
    assert args.imports == ["a", "b", "c"]


def _weights_and_adam(model) -> dict:
    import torch

    state = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for i, entry in model.policy.optimizer.state_dict()["state"].items():
        state.update({f"adam.{i}.{k}": torch.as_tensor(v).clone() for k, v in entry.items()})
    return state


def test_trained_agent_continues_from_the_zips_weights(env_dirs, first_run, tmp_path):
    import torch

    from sb3_pref import IQL
    from sb3_pref.zoo.experiment import Experiment

    _, dataset = env_dirs
    agent = first_run / "point-reach.zip"  # a fresh start with tiny_args ends with these weights
    argv = [*tiny_args(dataset, tmp_path / "step0"), "-i", str(agent)]
    parser = train_cmd.build_parser()
    exp = Experiment(parser.parse_args(argv), parser)
    exp.read_hyperparameters()
    exp.build_pipeline()
    model, _ = exp.setup_experiment()  # step 0 of the continued run
    start, saved = _weights_and_adam(model), _weights_and_adam(IQL.load(agent))
    assert start.keys() == saved.keys() and all(torch.equal(start[k], saved[k]) for k in saved)
    # the whole run: trained on from the zip, so its weights differ from the fresh start's
    assert train_cmd.main([*tiny_args(dataset, tmp_path / "logs"), "-i", str(agent), "--log-interval", "-2"]) == 0
    run = tmp_path / "logs" / "iql" / "point-reach_1"
    after = _weights_and_adam(IQL.load(run / "point-reach.zip"))
    assert any(not torch.equal(after[k], saved[k]) for k in saved if k.startswith("policy."))
    assert yaml.safe_load((run / "config.yml").read_text())["trained_agent"] == str(agent)
    assert json.loads((run / "summary.json").read_text())["trained_agent"] == str(agent)
    progress = pd.read_csv(run / "progress.csv")  # --log-interval -2: the evaluation rows only
    assert "train/n_updates" not in progress or progress["train/n_updates"].isna().all()
    assert progress["eval/mean_reward"].notna().sum() == 2


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--vec-env", "subproc"], "--vec-env does not apply: training is offline: the policy learns from the dataset "
         "and no env is stepped while it learns (evaluation workers: --n-eval-envs)"),
        (["--save-replay-buffer"], "--save-replay-buffer does not apply: training is offline"),
        (["--truncate-last-trajectory", "False"], "--truncate-last-trajectory does not apply: training is offline"),
        (["--track"], "--track does not apply: Weights & Biases tracking is not built in; -tb DIR writes TensorBoard logs"),
        (["--num-threads", "0"], "--num-threads must be a positive integer or -1 (torch's default), got 0"),
        (["--log-interval", "0"], "--log-interval must be a positive number of gradient steps, -1 (the yml's "
         "<algo>.log_interval) or -2 (no training rows), got 0"),
        (["--eval-env-kwargs", "max_episode_steps"], "--eval-env-kwargs 'max_episode_steps' must look like key:value"),
        (["--eval-env-kwargs", "colour:1"], "--eval-env-kwargs {'colour': 1}: PointReach.__init__() got an unexpected"),
        (["-i", "missing.zip"], "missing.zip: -i/--trained-agent must be a saved model (.zip file)"),
        (["--algo", "ipl", "--augment", "none", "-i", "FIRST"], "-i/--trained-agent holds a IQLPolicy, not --algo ipl's "
         "IPLPolicy"),
        (["-i", "FIRST", "-optimize"], "-i/--trained-agent continues one run; it cannot be combined with -optimize"),
    ],
)
def test_train_flags_bad_values_exit_2_with_one_line(env_dirs, first_run, tmp_path, capsys, extra, message):
    _, dataset = env_dirs
    extra = [str(first_run / "point-reach.zip") if e == "FIRST" else e for e in extra]
    capsys.readouterr()
    assert cli.main(["train", *tiny_args(dataset, tmp_path / "logs"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("sb3-pref train: error: ") and message in err, err
    assert not (tmp_path / "logs").exists()


def test_a_run_config_given_back_keeps_its_env_kwargs(env_dirs, first_run, tmp_path):
    from sb3_pref.zoo.experiment import Experiment

    _, dataset = env_dirs
    config = yaml.safe_load((first_run / "config.yml").read_text())
    config["env_kwargs"] = {"max_episode_steps": 9}  # as a run trained with --env-kwargs max_episode_steps:9 writes it
    (tmp_path / "run.yml").write_text(yaml.safe_dump(config))
    parser = train_cmd.build_parser()

    def resolved(*extra: str) -> Experiment:
        exp = Experiment(parser.parse_args([*tiny_args(dataset, tmp_path / "logs"), "-conf", str(tmp_path / "run.yml"),
                                            *extra]), parser)  # fmt: skip
        exp.read_hyperparameters()
        return exp

    exp = resolved()
    assert exp.env_kwargs == exp.eval_env_kwargs == {"max_episode_steps": 9}
    exp = resolved("--env-kwargs", "max_episode_steps:5")  # rl-zoo: the command line replaces the config's
    assert exp.env_kwargs == exp.eval_env_kwargs == {"max_episode_steps": 5}
    assert not (tmp_path / "logs").exists()


def _killed_at_40(train):
    def killed_train(self, *args, **kwargs):
        if self.num_timesteps == 40:
            raise _Killed("killed at step 40")
        return train(self, *args, **kwargs)

    return killed_train


def _recorded(method, out: list):
    def recorded(self):
        out.append(method(self))
        return out[-1]

    return recorded


def test_an_overlapped_run_killed_and_resumed_ends_as_the_synchronous_run(env_dirs, tmp_path, monkeypatch):
    """Evaluations beside the training (two workers), killed after its evaluation at 30 and resumed, end with the
    weights, evaluations.npz bytes and eval rows of a run that evaluated synchronously and was never stopped; the
    resume point written for an evaluation step records that step's result."""
    import torch as th

    from sb3_pref import IQL
    from sb3_pref.evaluation import BatchedEvalCallback

    _, dataset = env_dirs
    runs = {}
    for name, overlap in (("whole", "false"), ("killed", "true")):
        argv = [*tiny_args(dataset, tmp_path / name, "log_interval:10", f"eval.overlap:{overlap}"), *RESUME_PARAMS,
                "--n-eval-envs", "2"]  # fmt: skip
        args = train_cmd.build_parser().parse_args(argv)
        args._argv = argv
        runs[name] = tmp_path / name / "iql" / "point-reach_1"
        if name == "whole":
            assert train_cmd.run(args) == 0
            continue
        submitted = []
        with monkeypatch.context() as mp:
            mp.setattr(IQL, "train", _killed_at_40(IQL.train))
            mp.setattr(BatchedEvalCallback, "_submit", _recorded(BatchedEvalCallback._submit, submitted))
            with pytest.raises(_Killed):
                train_cmd.run(args)
        assert submitted == [True, True]  # the evaluations at 15 and 30 ran beside the training
    whole, killed = runs["whole"], runs["killed"]
    point = json.loads((killed / "resume.json").read_text())
    assert point["step"] in (15, 30)  # 30's is written once its evaluation is recorded
    with np.load(whole / "evaluations.npz") as npz:
        means = npz["results"].mean(axis=1)[npz["timesteps"] <= point["step"]]
    assert point["best_mean_reward"] == float(max(means))
    _mark_killed(killed)
    assert train_cmd.main(["--resume", str(killed), "--verbose", "0"]) == 0
    a, b = IQL.load(whole / "point-reach.zip"), IQL.load(killed / "point-reach.zip")
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert [k for k in sa if not th.equal(sa[k], sb[k])] == []
    assert (whole / "evaluations.npz").read_bytes() == (killed / "evaluations.npz").read_bytes()
    cols = ["time/total_timesteps", "eval/mean_reward", "eval/success_rate"]
    rows = [pd.read_csv(run / "progress.csv").dropna(subset=["eval/mean_reward"])[cols].reset_index(drop=True)
            for run in (whole, killed)]  # fmt: skip
    pd.testing.assert_frame_equal(rows[0], rows[1])
    sa, sb = (json.loads((run / "summary.json").read_text()) for run in (whole, killed))
    assert (sb["success_rate"], sb["mean_return"]) == (sa["success_rate"], sa["mean_return"])


def test_long_stages_say_how_long_they_will_take(env_dirs, tmp_path, capsys):
    """One line per long stage: the training's from its first steps (the first one, which sets up, untimed), the
    final evaluation's from the last one; none with --verbose 0."""
    _, dataset = env_dirs
    argv = [*tiny_args(dataset, tmp_path / "loud"), "--verbose", "1"]
    assert train_cmd.main(argv) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("[sb3-pref] iql: 30 gradient steps, about ")]
    assert len(lines) == 1 and lines[0].endswith(" steps/s over 29 steps)"), out  # 30 steps take under 2 s
    assert len([line for line in out.splitlines() if line.startswith("[sb3-pref] evaluate: 2 episodes, about ")]) == 1
    # after the first of its evaluations (steps 15 and 30), the training's time with them
    with_evals = [line for line in out.splitlines() if line.startswith("[sb3-pref] iql: with its ")]
    assert len(with_evals) == 1 and re.fullmatch(
        r"\[sb3-pref\] iql: with its 2 evaluations, about \d+ s in all \(an evaluation holds the training \d+ s\)",
        with_evals[0]), out  # fmt: skip
    assert train_cmd.main(tiny_args(dataset, tmp_path / "quiet")) == 0
    assert "[sb3-pref]" not in capsys.readouterr().out


def test_the_training_time_with_its_evaluations_counts_those_to_come():
    """The second line's arithmetic: the steps left at the training's own rate (the time evaluations held it
    taken out), plus each evaluation to come at what the ones so far held it."""
    from types import SimpleNamespace

    from sb3_pref.utils import StageEstimate
    from sb3_pref.zoo.experiment import _EstimateCallback

    def line(steps: int, step: int, restored: list[int]) -> str:
        estimate = StageEstimate("iql", f"{steps} gradient steps", steps, "steps")
        ev = SimpleNamespace(eval_freq=250, evaluations_timesteps=list(restored), wait_seconds=0.0)
        tick = _EstimateCallback(estimate, ev, 1000)
        tick.num_timesteps = step - 1
        assert tick._on_step() and len(ev.evaluations_timesteps) == len(restored)  # no evaluation of its own yet
        ev.evaluations_timesteps.append(step - 1)
        ev.wait_seconds = 20.0
        tick.num_timesteps = step
        estimate.start = time.perf_counter() - 100.0  # 100 s so far, 20 of them evaluating
        with contextlib.redirect_stdout(io.StringIO()) as out:
            assert tick._on_step() and tick.eval_callback is None
        return out.getvalue()

    # 251 steps in 80 s; 749 left at that rate (239 s) and 3 evaluations at 20 s: 100 + 239 + 60 s
    assert line(1000, 251, []) == ("[sb3-pref] iql: with its 4 evaluations, about 6.6 min in all "
                                   "(an evaluation holds the training 20 s)\n")  # fmt: skip
    # resumed at step 500 (its evaluations at 250 and 500 restored): 251 steps since, 249 left (79 s), 1 evaluation to come
    assert line(500, 751, [250, 500]) == ("[sb3-pref] iql: with its 2 evaluations, about 3.3 min in all "
                                          "(an evaluation holds the training 20 s)\n")  # fmt: skip
